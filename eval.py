"""Eval a torchparse model: see `python eval.py --help` (same as `python -m torchparse eval`)."""

import sys

from torchparse.cli import eval_main

if __name__ == "__main__":
    sys.exit(eval_main())
