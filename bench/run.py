"""The benchmark suite from a checkout: ``python bench/run.py [options]`` (see ``bench/suite.py``)."""

import sys

from suite import main

if __name__ == "__main__":
    sys.exit(main())
