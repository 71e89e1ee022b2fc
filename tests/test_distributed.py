"""Training under torchrun with DistributedDataParallel (2 CPU processes, gloo) gives the result of
one process, up to floating-point noise."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from torchparse.learning.learn import shard_batch

ARGS = ["--train-images", "16", "--test-images", "4", "--orientations", "6", "--batch-size", "6"]
# SGD: Adam's first steps are lr * sign(gradient), which turns float noise in a near-zero gradient into
# a full step either way, so only SGD lets "the same result up to floating-point noise" be checked tightly
ARGS += ["--epochs", "2", "--region-epochs", "1", "--seed", "3", "--optimizer", "sgd", "--lr", "0.002"]


def test_each_process_gets_its_share_of_a_batch():
    batch = [7, 3, 9, 4, 1]
    shares = [shard_batch(batch, rank, 2) for rank in range(2)]
    assert shares == [([7, 9, 1], 1.0), ([3, 4], 1.0)]
    assert shard_batch([5], 1, 2) == ([5], 0.0)  # nothing left for rank 1: a zero-weight step


def _run(command: list[str], out, tmp_path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [*command, "-m", "torchparse", "train", "--out", str(out), *ARGS],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]


@pytest.mark.skipif(not torch.distributed.is_available(), reason="this torch build has no torch.distributed")
def test_two_processes_train_to_the_result_of_one(tmp_path):
    single, double = tmp_path / "one", tmp_path / "two"
    _run([sys.executable], single, tmp_path)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    _run(torchrun, double, tmp_path)
    for name in ("edge.pt", "model.pt"):
        a = torch.load(single / name, weights_only=True)
        b = torch.load(double / name, weights_only=True)
        assert a["epoch"] == b["epoch"]
        torch.testing.assert_close(torch.tensor(a["history"]), torch.tensor(b["history"]), rtol=1e-5, atol=1e-5)
        for key, value in a["state_dict"].items():
            torch.testing.assert_close(b["state_dict"][key], value, rtol=1e-4, atol=1e-5, msg=f"{name}: {key}")
    # rank 0 alone wrote the files and the report
    assert sorted(p.name for p in double.iterdir()) == sorted(p.name for p in single.iterdir())
