"""Train a torchparse model: see `python train.py --help` (same as `python -m torchparse train`)."""

import sys

from torchparse.cli import train_main
from torchparse.cli.common import flush_subnormals

if __name__ == "__main__":
    flush_subnormals()
    sys.exit(train_main())
