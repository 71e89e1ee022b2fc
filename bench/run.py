"""The benchmark suite from a checkout: ``python bench/run.py [options]`` is
``python -m torchparse.bench [options]`` (see :mod:`torchparse.bench`)."""

import sys

from torchparse.bench import main

if __name__ == "__main__":
    sys.exit(main())
