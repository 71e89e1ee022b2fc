"""``python -m torchparse train|eval|parse|export ...``"""

import sys

from .cli import eval_main, export_main, parse_main, train_main
from .cli.common import flush_subnormals

COMMANDS = {"train": train_main, "eval": eval_main, "parse": parse_main, "export": export_main}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``python -m torchparse train|eval|parse|export ...`` to its command."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        print(
            f"usage: python -m torchparse {{{'|'.join(COMMANDS)}}} [options]   (--help after a command for its options)"
        )
        return 2
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    flush_subnormals()
    sys.exit(main())
