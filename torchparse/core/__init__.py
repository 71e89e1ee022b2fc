"""The tree-CRF core: skeletons and part trees, semirings and their fast paths, pairwise terms,
message passing, ``PoseDistribution`` (a ``StructuredDistribution``), mixtures of them
(``MixtureDistribution``) and ``TreeCRF``."""
