"""The tree-CRF core: skeletons and part trees, semirings and their fast paths, pairwise terms,
message passing, ``PoseDistribution`` and ``TreeCRF``."""
