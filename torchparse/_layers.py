"""The layers of torchparse, bottom to top: the subpackages and top-level modules of the package.

A module may import modules of its own layer and of the layers below it, never of one above, and
no two modules import each other, directly or around a loop (imports inside functions and
``TYPE_CHECKING`` blocks count as imports). The package's own ``__init__``, which gathers the
public names, stands above every layer. ``tests/test_layers.py`` checks all of it;
``docs/design.md`` gives the reason for each place.
"""

LAYERS = (
    "_layers",  # this declaration
    "allocator",  # the process's memory allocator setting
    "gradmode",  # the one test of whether an operation records a graph; forward values in every grad mode
    "caching",  # the one cache a module keeps its derived values in
    "unary",  # image -> features -> unaries; the orientations and the state grid
    "core",  # the tree CRF over unaries: semirings, message passing, PoseDistribution, TreeCRF
    "data",  # data sets of images with keypoints, prepared batches
    "parsing",  # the pipeline: edge and region models, the iterative parser, scales, checkpoints
    "evaluation",  # scores and pictures of parses
    "learning",  # training the models
    "testing",  # a toy model for examples and tests
    "cli",  # the commands
    "__main__",  # python -m torchparse
)
