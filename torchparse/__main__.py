"""``python -m torchparse train|eval|parse|export ...``"""

import sys

from .cli.common import flush_subnormals

COMMANDS = {
    "train": "train a model (the edge model, then the region model); the same as train.py",
    "eval": "the paper's score, strict PCP and PCK of a model on a data set split; the same as eval.py",
    "parse": "parse photos: a picture and a JSON of the pose for each (the shipped people model by default)",
    "export": "copy a trained pipeline into a small file of its weights (as the shipped models are)",
}


def usage() -> str:
    """The commands, one line each.

    Examples:
        >>> from torchparse.__main__ import usage
        >>> print(usage().splitlines()[0])
        usage: python -m torchparse COMMAND [options]   (python -m torchparse COMMAND --help: its options)
    """
    lines = ["usage: python -m torchparse COMMAND [options]   (python -m torchparse COMMAND --help: its options)", ""]
    lines += ["commands:"] + [f"  {name:<8}{what}" for name, what in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``python -m torchparse train|eval|parse|export ...`` to its command.

    Examples:
        >>> from torchparse.__main__ import main
        >>> try:
        ...     main(["parze"])
        ... except SystemExit as stop:
        ...     print(stop)
        python -m torchparse: unknown command 'parze'; choose from train, eval, parse, export (--help lists them)
    """
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] not in COMMANDS:
        raise SystemExit(
            f"python -m torchparse: unknown command {argv[0]!r}; choose from {', '.join(COMMANDS)} (--help lists them)"
        )
    from . import cli  # the commands import torch and the models: only once a command is named

    run = {"train": cli.train_main, "eval": cli.eval_main, "parse": cli.parse_main, "export": cli.export_main}
    return run[argv[0]](argv[1:])


if __name__ == "__main__":
    flush_subnormals()
    sys.exit(main())
