"""The commands as a user meets them: the README's commands, help texts, refusals that end in one
line and a non-zero status, runs that do not overwrite each other, Ctrl-C without a traceback."""

from __future__ import annotations

import argparse
import os
import re
import shlex
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchparse.cli import eval as eval_command
from torchparse.cli import eval_main, train_main
from torchparse.cli import export as export_command
from torchparse.cli import parse as parse_command
from torchparse.cli import train as train_command
from torchparse.cli.common import HelpFormatter

REPO = Path(__file__).resolve().parents[1]
PARSERS = {
    "train": train_command._parser,
    "eval": eval_command._parser,
    "parse": parse_command._parser,
    "export": export_command._parser,
}
TINY = ["--train-images", "4", "--test-images", "2", "--image-size", "48", "40", "--orientations", "4"]
TINY += ["--epochs", "1", "--region-epochs", "0"]


DOCUMENTS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def readme_commands() -> list[str]:
    """Every command of the ``bash`` blocks of the README and the docs pages, continuation lines
    joined, comments dropped."""
    commands, inside = [], False
    lines = [line for page in DOCUMENTS for line in page.read_text().splitlines()]
    for line in lines:
        if line.startswith("```"):
            inside = line.strip() == "```bash" if not inside else False
            continue
        if inside:
            commands.append(line)
    joined = "\n".join(commands).replace("\\\n", " ")
    return [c for c in (shlex.split(line, comments=True) for line in joined.splitlines()) if c]


def command_of(words: list[str]) -> tuple[str, list[str]] | None:
    """``(command, its options)`` of a README command that runs one of torchparse's commands."""
    if words[:3] == [".venv/bin/python", "-m", "torchparse"] and len(words) > 3:
        return words[3], words[4:]
    if len(words) > 1 and words[1] in ("train.py", "eval.py"):
        return words[1][:-3], words[2:]
    return None


def test_every_readme_command_runs_the_virtual_environment_and_its_options_exist():
    commands = readme_commands()
    assert len(commands) >= 15
    for words in commands:
        first = words[0]
        assert first in (".venv/bin/python", ".venv/bin/pip", ".venv/bin/torchrun", "python3", "bash"), words
        if first == "python3":  # the install line makes the environment
            assert words[1:4] == ["-m", "venv", ".venv"], words
        found = command_of(words)
        if found:
            name, options = found
            PARSERS[name]().parse_args(options)  # every option and value exists (exits 2 otherwise)


@pytest.mark.parametrize("command", ["-m torchparse --help", "train.py --help", "eval.py --help"])
def test_readme_style_commands_run_in_a_fresh_shell(command):
    # the environment running the tests (the README's .venv, or CI's own) from a bare shell
    python = shlex.quote(sys.executable)
    shell = subprocess.run(
        ["env", "-i", "PATH=/usr/bin:/bin", "bash", "-c", f"cd {shlex.quote(str(REPO))} && {python} {command}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert shell.returncode == 0, shell.stderr
    assert "usage:" in shell.stdout


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_option_has_help_and_says_its_default(name):
    parser = PARSERS[name]()
    assert parser.formatter_class is HelpFormatter
    formatter = HelpFormatter(name)
    one_of = {a for group in parser._mutually_exclusive_groups if group.required for a in group._group_actions}
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{name}: {action.option_strings or action.dest} has no help"
        flag = isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction)
        if action.option_strings and not action.required and not flag and action not in one_of:
            text = formatter._get_help_string(action)
            assert "default" in text, f"{name}: {action.option_strings[0]} does not say its default: {text!r}"


def test_the_module_lists_its_commands_and_names_an_unknown_one():
    from torchparse.__main__ import main

    assert main(["--help"]) == 0
    with pytest.raises(SystemExit, match="unknown command 'parze'"):
        main(["parze"])


def _one_line_refusal(argv: list[str], cwd: Path, *patterns: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "torchparse", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else ""
    assert done.returncode != 0, done.stdout
    assert "Traceback" not in done.stderr, done.stderr
    for pattern in patterns:
        assert re.search(pattern, last), last
    return last


def test_a_wrong_root_ends_in_one_line_naming_the_option(tmp_path):
    _one_line_refusal(["train", "--dataset", "parse", "--root", str(tmp_path / "PARS")], tmp_path, "--root", "PARS")
    lsp_like = tmp_path / "lsp"
    lsp_like.mkdir()
    (lsp_like / "joints.mat").write_bytes(b"")
    _one_line_refusal(["train", "--dataset", "parse", "--root", str(lsp_like)], tmp_path, "--root", "PARSE labels")
    _one_line_refusal(["train", "--extra", f"lsp={tmp_path}/none"], tmp_path, "--extra lsp=", "not found")


def test_a_shipped_model_started_elsewhere_asks_for_root_and_synthetic_refuses_a_root(tmp_path):
    _one_line_refusal(["eval", "--pretrained", "parse"], tmp_path, "not found from", "pass --root")
    with pytest.raises(SystemExit, match=r"--root .*synthetic draws its images"):
        train_main(["--out", str(tmp_path / "run"), "--root", str(tmp_path), *TINY])


def test_a_run_does_not_overwrite_another_and_resume_keeps_its_own_settings(tmp_path, capsys):
    out = tmp_path / "run"
    assert train_main(["--out", str(out), *TINY]) == 0
    first = (out / "edge.pt").stat().st_mtime_ns
    with pytest.raises(SystemExit, match=r"already holds a run \(edge.pt\): --resume continues it, --force"):
        train_main(["--out", str(out), *TINY])
    with pytest.raises(SystemExit, match=r"--resume: the run in .* was started with --epochs 1, not 2"):
        train_main(["--out", str(out), "--resume", "--epochs", "2"])
    assert (out / "edge.pt").stat().st_mtime_ns == first  # nothing written by the refusals
    assert train_main(["--out", str(out), "--resume"]) == 0  # its own settings: finished, nothing to train
    assert (out / "edge.pt").stat().st_mtime_ns == first
    assert train_main(["--out", str(out), "--force", *TINY[:-4], "--epochs", "2", "--region-epochs", "0"]) == 0
    from torchparse.learning.learn import load_checkpoint

    _, saved = load_checkpoint(out / "edge.pt")
    assert saved["epoch"] == 2 and not (out / "model.pt").exists()


def test_the_default_output_folder_is_named_after_the_data_set(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert train_main(TINY) == 0
    assert (tmp_path / "runs" / "synthetic" / "edge.pt").exists()


def test_checkpoints_follow_the_umask(tmp_path):
    from torchparse.parsing.checkpoint import save_checkpoint

    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "m.pt", {"model_config": {}})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.pt").stat().st_mode) == 0o644


def test_a_checkpoint_refusal_never_suggests_weights_only_false(tmp_path):
    import torch

    torch.save({"model_config": {}, "extra": argparse.Namespace(a=1)}, tmp_path / "pickled.pt")
    with pytest.raises(SystemExit) as stop:
        eval_main(["--checkpoint", str(tmp_path / "pickled.pt")])
    message = str(stop.value)
    assert "argparse.Namespace" in message and "weights_only=False" not in message


def test_ctrl_c_ends_a_command_in_one_line_with_status_130(tmp_path):
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "torchparse",
            "eval",
            "--pretrained",
            "parse",
            "--dataset",
            "synthetic",
        ],
        cwd=tmp_path,
        # a shell's background job ignores SIGINT, and its children inherit that: Ctrl-C's default here
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    seen = []
    try:
        deadline = time.monotonic() + 120
        while not any(" INFO " in line or " WARNING " in line for line in seen):  # running once it logs
            seen.append(process.stderr.readline())
            assert seen[-1] and time.monotonic() < deadline, f"eval ended or stalled before it logged: {seen}"
        time.sleep(1.0)
        process.send_signal(signal.SIGINT)
        rest = process.communicate(timeout=60)[1]
    finally:
        process.kill()
    assert process.returncode == 130, (seen, rest)
    assert "Traceback" not in rest and "interrupted" in rest


def test_log_lines_go_above_the_progress_bars_each_message_once(capsys):
    import logging

    from torchparse.cli.common import _ProgressBarHandler

    logger = logging.getLogger("torchparse.test_cli")
    handler = _ProgressBarHandler()
    logger.addHandler(handler)
    logger.propagate = False
    try:
        for _ in range(3):  # as a data set's note comes from every split and iteration reading it
            logger.warning("2 of 160 images have labelled joints outside the image")
        logger.warning("another note")
    finally:
        logger.removeHandler(handler)
        logger.propagate = True
    err = capsys.readouterr().err
    assert err.count("2 of 160 images") == 1 and err.count("another note") == 1
