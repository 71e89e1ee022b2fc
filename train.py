"""Train a torchparse model: see `python train.py --help` (same as `python -m torchparse train`)."""

import sys

from torchparse.cli import train_main

if __name__ == "__main__":
    sys.exit(train_main())
