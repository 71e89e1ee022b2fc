"""The tree-CRF core: skeletons, semirings and their fast paths, pairwise terms, message passing,
``PoseDistribution`` and ``TreeCRF``."""
