"""Eval a torchparse model: see `python eval.py --help` (same as `python -m torchparse eval`)."""

import sys

from torchparse.cli import eval_main
from torchparse.cli.common import flush_subnormals

if __name__ == "__main__":
    flush_subnormals()
    sys.exit(eval_main())
