"""Pose coding, geometry fitting, CRF training, checkpoints and the two scripts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchparse.cli import eval_main, train_main
from torchparse.data import SyntheticFigures
from torchparse.evaluation.metrics import strict_pcp
from torchparse.learning.learn import TrainConfig, evaluate, load_checkpoint, prepare, train
from torchparse.learning.learn import _batch_inputs as _inputs
from torchparse.parsing.model import PoseModel, UnsupportedPoseError
from torchparse.parsing.pose import PartTree, decode_poses, encode_poses, fit_geometry
from torchparse.unary.features import edge_map

FIGURES = {"image_size": (96, 80), "clutter": 10, "size": (0.75, 0.85), "textures": ("flat", "noise")}


@pytest.fixture(scope="module")
def tree():
    return PartTree.human10()


@pytest.fixture(scope="module")
def synthetic():
    train_set = prepare(list(SyntheticFigures(64, seed=1, **FIGURES)), edge_map)
    test_set = prepare(list(SyntheticFigures(40, seed=2, **FIGURES)), edge_map)
    return train_set, test_set


@pytest.mark.parametrize("T, stride", [(12, 1), (24, 2), (8, 3)])
def test_poses_to_joints_to_poses_is_exact(T, stride):
    """With no keypoint shared between part ends, decoding then encoding is the identity."""
    from torchparse.parsing.pose import PartSpec

    two = PartTree(
        ["a0", "a1", "b0", "b1"],
        [PartSpec("p", None, ("a0",), ("a1",)), PartSpec("q", "p", ("b0",), ("b1",))],
        [0, 1, 2, 3],
    )
    rng = np.random.default_rng(T)
    poses = np.stack([rng.integers(0, T, (200, 2)), rng.integers(0, 60, (200, 2)), rng.integers(0, 60, (200, 2))], -1)
    joints = decode_poses(two, poses, [17.3, 9.6], T, stride)
    again, known = encode_poses(two, joints, None, T, stride)
    assert known.all() and np.array_equal(again, poses)
    # and the angle convention: orientation t points along (sin, cos) of 2 pi t / T from the anchor
    t = poses[:, 0, 0]
    direction = (joints[:, 1] - joints[:, 0]) / 17.3
    assert np.allclose(direction, np.stack([np.sin(2 * math.pi * t / T), np.cos(2 * math.pi * t / T)], -1))


def test_joints_to_poses_and_back_is_close(tree):
    data = SyntheticFigures(30, seed=5, image_size=(160, 128))
    joints = np.stack([e.joints for e in data])
    geometry = fit_geometry(tree, joints, None, 48, 1)
    poses, known = encode_poses(tree, joints, None, 48, 1)
    assert known.all()
    back = decode_poses(tree, poses, geometry.lengths, 48, 1)
    err = np.linalg.norm(back - joints, axis=-1)
    # anchors are exact to half a cell; far ends move with the angle step and the length jitter
    assert np.median(err) < 3.0, np.median(err)
    assert err[:, [8, 9, 12]].max() <= 0.75  # shoulders and the neck are anchors


def test_geometry_holds_every_training_pose_and_learns_offsets(tree):
    data = SyntheticFigures(40, seed=3, image_size=(160, 128))
    joints = np.stack([e.joints for e in data])
    for T, stride, bin_size in [(12, 2, 1), (24, 4, 2)]:
        geometry = fit_geometry(tree, joints, None, T, stride, bin_size, margin_bins=0)
        model = PoseModel(tree, geometry, T, stride)
        poses, _ = model.encode(joints, None, [(160, 128)] * len(joints))
        model.check_supported(poses)  # raises if any training pose falls outside the bins
        assert all(n % 2 == 1 for pair in geometry.num_bins for n in pair)
    # a lower arm hangs from the end of its upper arm: mean offset = (upper arm length, 0)
    up = tree.names.index("left_upper_arm")
    low = tree.names.index("left_lower_arm")
    assert abs(geometry.mean_offsets[low][0] - geometry.lengths[up]) < 1.0
    assert abs(geometry.mean_offsets[low][1]) < 1.0


def test_an_unsupported_training_pose_is_a_clear_error(tree, synthetic):
    train_set, _ = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 8, 4, margin_bins=0)
    model = PoseModel(tree, geometry, 8, 4)
    joints = train_set.joints.copy()
    joints[3, tree.keypoints.index("left_wrist")] += (60.0, 0.0)  # an arm stretched far beyond any training arm
    joints[3, tree.keypoints.index("left_wrist"), 0] = min(joints[3, 11, 0], 79)
    train_set.joints[3, :, :] = joints[3]
    train_set.joints[3, tree.keypoints.index("left_elbow")] = (0.0, 0.0)
    try:
        with pytest.raises(UnsupportedPoseError, match=r"image synthetic_1_00003.png: part 'left_(upper|lower)_arm'"):
            train(model, train_set, TrainConfig(epochs=1))
    finally:
        train_set.joints[:] = prepare(list(SyntheticFigures(64, seed=1, **FIGURES)), edge_map).joints


def _pcp(model, data):
    result = evaluate(model, data)
    correct, valid = strict_pcp(result["joints"], data.joints)
    return correct.sum() / valid.sum(), result


def test_training_beats_an_untrained_model(tree, synthetic):
    train_set, test_set = synthetic
    torch.manual_seed(0)
    geometry = fit_geometry(tree, train_set.joints, None, 12, 2)
    model = PoseModel(tree, geometry, 12, 2)
    before, result0 = _pcp(model, test_set)
    history = train(model, train_set, TrainConfig(epochs=4, batch_size=8, lr=0.02, weight_decay=1e-3))
    after, result = _pcp(model, test_set)
    assert history[-1] < history[0]
    assert after > before + 0.1, (before, after)
    supported = np.isfinite(result["log_prob"])
    assert (-result["log_prob"][supported]).mean() < (-result0["log_prob"][supported]).mean()


def test_training_is_reproducible(tree, synthetic):
    train_set, _ = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 6, 4)
    models = [PoseModel(tree, geometry, 6, 4) for _ in range(2)]
    for m in models:
        train(m, train_set, TrainConfig(epochs=1, batch_size=16, seed=3))
    for a, b in zip(models[0].parameters(), models[1].parameters(), strict=True):
        assert torch.equal(a, b)


def test_checkpoint_round_trip(tree, synthetic, tmp_path):
    train_set, test_set = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 6, 4)
    model = PoseModel(tree, geometry, 6, 4)
    path = tmp_path / "model.pt"
    train(model, train_set, TrainConfig(epochs=1, batch_size=16), checkpoint=path)
    raw = torch.load(path, weights_only=True)
    assert raw["epoch"] == 1 and "skeleton" in raw and "train_config" in raw
    loaded, _ = load_checkpoint(path)
    for (na, a), (nb, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert na == nb and torch.equal(a, b)
    assert np.array_equal(evaluate(model, test_set)["joints"], evaluate(loaded, test_set)["joints"])


def test_scripts_train_then_eval(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "--out",
        str(out),
        "--epochs",
        "1",
        "--train-images",
        "16",
        "--test-images",
        "6",
        "--image-size",
        "80",
        "64",
        "--orientations",
        "6",
        "--batch-size",
        "8",
        "--region-epochs",
        "1",
    ]
    assert train_main(args) == 0
    printed = capsys.readouterr().out
    assert "strict PCP" in printed and "PCK@0.1" in printed and "-log P(L_gt | I)" in printed
    assert "Iter 0" in printed and "Iter 2" in printed
    for name in ("edge.pt", "model.pt", "filters-edge.png", "filters-region.png", "test_metrics.json"):
        assert (out / name).exists(), name
    assert [m["iteration"] for m in json.loads((out / "test_metrics.json").read_text())] == [0, 1, 2]
    predictions = tmp_path / "pred.json"
    args = ["--checkpoint", str(out / "model.pt"), "--predictions", str(predictions), "--iterations", "1"]
    assert eval_main(args) == 0
    entries = json.loads(predictions.read_text())
    assert len(entries) == 6 and entries[0]["image"].startswith("synthetic_")
    assert np.array(entries[0]["joints"]).shape == (14, 2)
    printed = capsys.readouterr().out
    assert "overall" in printed and "Iter 1" in printed and "Iter 2" not in printed
    assert eval_main(["--checkpoint", str(out / "edge.pt")]) == 0  # an edge model alone: Iter 0 only
    assert "Iter 1" not in capsys.readouterr().out
    # batches of 4 (the CPU default is 1) give the same metrics
    one, four = tmp_path / "one.json", tmp_path / "four.json"
    assert eval_main(["--checkpoint", str(out / "model.pt"), "--metrics", str(one)]) == 0
    assert eval_main(["--checkpoint", str(out / "model.pt"), "--metrics", str(four), "--batch-size", "4"]) == 0
    a, b = json.loads(one.read_text()), json.loads(four.read_text())
    assert [m["pcp"] for m in a] == [m["pcp"] for m in b]
    scores = [[m["score"]["mean_neg_log_prob"] for m in metrics] for metrics in (a, b)]
    np.testing.assert_allclose(scores[0], scores[1], rtol=1e-4)
    with pytest.raises(SystemExit, match="--batch-size must be at least 1"):
        eval_main(["--checkpoint", str(out / "model.pt"), "--batch-size", "0"])


def test_resume_continues_to_the_same_result(tree, synthetic, tmp_path):
    train_set, _ = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 6, 4)
    straight = PoseModel(tree, geometry, 6, 4)
    train(straight, train_set, TrainConfig(epochs=2, batch_size=16, seed=5))
    path = tmp_path / "model.pt"
    first = PoseModel(tree, geometry, 6, 4)
    train(first, train_set, TrainConfig(epochs=1, batch_size=16, seed=5), checkpoint=path)
    resumed, checkpoint = load_checkpoint(path)
    history = train(
        resumed, train_set, TrainConfig(epochs=2, batch_size=16, seed=5), checkpoint=path, resume=checkpoint
    )
    assert len(history) == 2 and torch.load(path, weights_only=True)["epoch"] == 2
    for a, b in zip(straight.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_a_non_finite_loss_stops_training_and_names_the_step(tree, synthetic, tmp_path, monkeypatch):
    train_set, _ = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 6, 4)
    model = PoseModel(tree, geometry, 6, 4)
    path = tmp_path / "model.pt"
    train(model, train_set, TrainConfig(epochs=1, batch_size=16), checkpoint=path)
    kept = path.read_bytes()
    monkeypatch.setattr(model, "nll", lambda *a, **k: torch.full((2,), float("nan"), requires_grad=True))
    with pytest.raises(FloatingPointError, match=r"at step 4 \(epoch 2\)"):
        train(
            model,
            train_set,
            TrainConfig(epochs=2, batch_size=16),
            checkpoint=path,
            resume=torch.load(path, weights_only=True),
        )
    assert path.read_bytes() == kept


def test_training_marginalises_unlabelled_parts(tree, synthetic):
    from torchparse.learning.learn import Prepared, subset, unreachable_poses

    train_set, test_set = synthetic
    labelled = train_set.labelled.copy()
    labelled[::3, 6] = False  # right wrist: the right lower arm is latent in every third image
    labelled[1::4, 13] = False  # head top: the head
    partial = Prepared(train_set.features, train_set.joints, labelled, train_set.names)
    geometry = fit_geometry(tree, partial.joints, partial.labelled, 6, 4)
    model = PoseModel(tree, geometry, 6, 4)
    assert unreachable_poses(model, partial) == []
    history = train(model, partial, TrainConfig(epochs=1, batch_size=16))
    assert np.isfinite(history).all()
    scored = evaluate(model, Prepared(test_set.features, test_set.joints, labelled[: len(test_set)], test_set.names))
    complete = evaluate(model, test_set)
    assert np.isfinite(scored["log_prob"]).all()
    latent = ~labelled[: len(test_set)].all(1)
    # leaving parts out can only make the labelled rest more probable
    assert (scored["log_prob"][latent] >= complete["log_prob"][latent] - 1e-4).all()
    assert np.allclose(scored["log_prob"][~latent], complete["log_prob"][~latent], atol=1e-4)
    assert len(subset(partial, [2, 0])) == 2 and subset(partial, [2, 0]).names == [partial.names[2], partial.names[0]]


def test_bins_can_cover_a_central_fraction_of_the_deviations(tree, synthetic):
    train_set, _ = synthetic
    full = fit_geometry(tree, train_set.joints, None, 12, 2, margin_bins=0)
    most = fit_geometry(tree, train_set.joints, None, 12, 2, margin_bins=0, coverage=0.8)
    assert all(a <= b for m, f in zip(most.num_bins, full.num_bins, strict=True) for a, b in zip(m, f, strict=True))
    assert most.num_bins != full.num_bins
    with pytest.raises(ValueError, match="coverage"):
        fit_geometry(tree, train_set.joints, None, 12, 2, coverage=0.0)
    from torchparse.learning.learn import unreachable_poses

    model = PoseModel(tree, most, 12, 2)
    outside = unreachable_poses(model, train_set)
    assert 0 < len(outside) < len(train_set)  # the outlying poses, and only those
    _, poses, _, _ = _inputs(model, train_set, outside)
    with pytest.raises(UnsupportedPoseError):
        model.check_supported(poses)


@pytest.mark.parametrize("stop_after", [1, 3])
def test_ctrl_c_saves_inside_an_epoch_and_resume_gives_the_straight_result(tree, synthetic, tmp_path, stop_after):
    """Train 2 epochs straight, or stop (as Ctrl-C does) after a few steps and resume from the save."""
    import torchparse.learning.learn as learn

    train_set, _ = synthetic
    geometry = fit_geometry(tree, train_set.joints, None, 6, 4)
    config = TrainConfig(epochs=2, batch_size=16, seed=5)  # 64 images: 4 batches an epoch
    straight = PoseModel(tree, geometry, 6, 4)
    straight_history = train(straight, train_set, config)

    class StopAfter(learn._StopRequested):
        calls = 0

        @property
        def requested(self):  # read once per step, before the step
            StopAfter.calls += 1
            return StopAfter.calls >= stop_after

        @requested.setter
        def requested(self, value):
            pass

    path = tmp_path / "model.pt"
    interrupted = PoseModel(tree, geometry, 6, 4)
    original = learn._StopRequested
    learn._StopRequested = StopAfter
    try:
        with pytest.raises(learn.TrainingInterruptedError, match=f"after batch {stop_after} of 4 in epoch 1"):
            train(interrupted, train_set, config, checkpoint=path)
    finally:
        learn._StopRequested = original
    saved = torch.load(path, weights_only=True)
    assert saved["epoch"] == 0 and saved["partial"]["batches"] == stop_after
    resumed, checkpoint = load_checkpoint(path)
    history = train(resumed, train_set, config, checkpoint=path, resume=checkpoint)
    np.testing.assert_allclose(history, straight_history, rtol=1e-6)
    for a, b in zip(straight.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_the_readme_custom_object_example_runs(tmp_path):
    """The README's "your own articulated object" quick start, smaller."""
    import torchparse as tp

    tree = tp.PartTree.from_dict(
        {
            "keypoints": ["hip", "knee", "ankle"],
            "keypoint_mirror": [0, 1, 2],
            "parts": [
                {"name": "thigh", "parent": None, "proximal": ["hip"], "distal": ["knee"]},
                {"name": "shin", "parent": "thigh", "proximal": ["knee"], "distal": ["ankle"]},
            ],
        }
    )
    data = prepare(list(tp.data.SyntheticFigures(16, part_tree=tree)), tp.EdgeFeatures())
    geometry = tp.fit_geometry(tree, data.joints, data.labelled, num_orientations=12, stride=2)
    model = tp.PoseModel(tree, geometry, num_orientations=12, stride=2)
    history = train(model, data, TrainConfig(epochs=2), checkpoint=tmp_path / "edge.pt")
    assert len(history) == 2 and history[1] < history[0] and (tmp_path / "edge.pt").exists()
    # predicting afterwards, as docs/usage.md shows (issue 30, fault 12: the example stopped at training)
    test = tp.data.SyntheticFigures(1, part_tree=tree, seed=1)[0]
    with torch.no_grad():
        poses = model.argmax(tp.EdgeFeatures()(test.image)[None], [test.image.shape[:2]])
    joints = model.decode(poses)[0]
    assert poses.shape == (1, 2, 3) and joints.shape == (3, 2) and np.isfinite(joints).all()
    page = (Path(__file__).resolve().parents[1] / "docs" / "usage.md").read_text()
    assert "model.argmax(tp.EdgeFeatures()(test.image)[None], [test.image.shape[:2]])" in page
    assert "print(dict(zip(tree.keypoints, joints.round(1).tolist())))" in page
