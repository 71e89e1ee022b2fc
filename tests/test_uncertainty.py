"""Part confidences against enumeration, and samples that reuse the upward pass of log Z."""

from __future__ import annotations

import pytest
import torch
from helpers import brute_force, make_crf

import torchparse as tp
from torchparse.core import passing
from torchparse.core.distribution import part_confidence
from torchparse.data import SyntheticFigures
from torchparse.testing import toy_parser

F64 = torch.float64


def _tiny(T: int, seed: int):
    crf = make_crf("chain", T, 1, num_bins=3, bin_size=1, seed=seed, mu_scale=0.7)
    feats = torch.randn(1, 2, 3, 3, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return crf, feats


def _circular(a: torch.Tensor, b: torch.Tensor, period: int) -> torch.Tensor:
    d = (a - b).abs() % period
    return torch.minimum(d, period - d)


def _brute_confidence(poses, scores, state, radius, orientation_radius, T):
    """``P(part i within the window of state[i])`` summed over every enumerated pose."""
    prob = (scores - torch.logsumexp(scores, 0)).exp()
    near = ((poses[:, :, 1:] - state[None, :, 1:]).abs() <= radius).all(-1)  # (N, K)
    if orientation_radius is not None:
        near &= _circular(poses[:, :, 0], state[None, :, 0], T) <= orientation_radius
    return (prob[:, None] * near).sum(0)


@pytest.mark.parametrize("T", [3, 4])
@pytest.mark.parametrize("radius, orientation_radius", [(0, 0), (0, None), (1, 0), (1, 1), (2, None), (0, 5)])
def test_part_confidence_matches_enumeration(T, radius, orientation_radius):
    crf, feats = _tiny(T, seed=T)
    poses, scores = brute_force(crf, feats)
    d = crf(feats)
    best = poses[scores.argmax()]
    assert torch.equal(d.argmax[0], best)  # the window is centred on the brute-force MAP pose
    expected = _brute_confidence(poses, scores, best, radius, orientation_radius, T)
    got = d.confidence(radius=radius, orientation_radius=orientation_radius)
    assert got.shape == (1, 3) and got.dtype == F64
    torch.testing.assert_close(got[0], expected, rtol=1e-9, atol=1e-12)
    # about any other pose too, e.g. one drawn from the posterior
    other = d.sample(1, torch.Generator().manual_seed(T))[0]
    expected = _brute_confidence(poses, scores, other[0], radius, orientation_radius, T)
    torch.testing.assert_close(part_confidence(d.marginals, other, radius, orientation_radius)[0], expected)


def test_part_confidence_edges_and_bad_arguments():
    marginals = torch.zeros(2, 1, 4, 3, 3)
    marginals[0, 0, 3, 0, 0] = 0.25  # orientation 3 is a neighbour of 0 on the circle
    marginals[0, 0, 0, 0, 0] = 0.75
    poses = torch.zeros(2, 1, 3, dtype=torch.long)  # image 1: nothing supported, all-zero marginals
    assert part_confidence(marginals, poses, 0, 1).tolist() == [[1.0], [0.0]]
    assert part_confidence(marginals, poses, 0, 0).tolist() == [[0.75], [0.0]]
    with pytest.raises(ValueError, match="radius"):
        part_confidence(marginals, poses, -1)
    with pytest.raises(ValueError, match="orientation_radius"):
        part_confidence(marginals, poses, 1, 1.5)
    with pytest.raises(ValueError, match="poses"):
        part_confidence(marginals, poses[:, :, :2])


def _count_upward(monkeypatch) -> dict:
    calls = {"upward": 0}
    real = passing.upward
    monkeypatch.setattr(
        "torchparse.core.distribution.upward",
        lambda *a: calls.__setitem__("upward", calls["upward"] + 1) or real(*a),
    )
    return calls


@pytest.mark.parametrize("first", ["marginals", "log_partition"])
def test_samples_reuse_the_upward_pass_and_are_the_same_draws(monkeypatch, first):
    crf, feats = _tiny(3, seed=7)
    fresh = crf(feats).sample(6, torch.Generator().manual_seed(0))
    calls = _count_upward(monkeypatch)
    d = crf(feats)
    _ = getattr(d, first)
    reused = d.sample(6, torch.Generator().manual_seed(0))
    assert calls["upward"] == 1  # the pass that gave log Z (and the marginals) serves the samples
    assert torch.equal(reused, fresh)


def test_samples_drawn_first_leave_log_partition_differentiable(monkeypatch):
    crf, feats = _tiny(3, seed=8)
    feats = feats.requires_grad_(True)
    d = crf(feats)
    d.sample(2)  # under no_grad: its beliefs cannot serve a gradient, so they are not kept
    assert d.log_partition.requires_grad
    (grad,) = torch.autograd.grad(d.log_partition.sum(), feats)
    assert bool(torch.isfinite(grad).all())
    calls = _count_upward(monkeypatch)
    with torch.no_grad():
        plain = crf(feats.detach())
        _ = plain.log_partition
        plain.sample(2)  # nothing needs a gradient: the beliefs are kept under no_grad too
    assert calls["upward"] == 1


def test_parser_results_carry_confidences_from_the_final_marginals():
    parser = tp.pretrained("parse")
    image = (torch.rand(150, 120, 3, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8).numpy()
    final = parser([image], iterations=0)[-1]
    confidence = final.distribution.confidence(radius=2)
    assert confidence.shape == (1, 10) and bool(((confidence >= 0) & (confidence <= 1)).all())
    torch.testing.assert_close(confidence, part_confidence(final.marginals, final.map_poses, 2, 1))


def test_low_confidence_parts_are_drawn_fainter():
    import numpy as np

    from torchparse.evaluation.viz import parse_figure

    image, maps = np.full((40, 30, 3), 128, np.uint8), np.zeros((2, 40, 30))
    best = np.array([[[8.0, 5.0], [8.0, 35.0]], [[22.0, 5.0], [22.0, 35.0]]])  # two vertical sticks, apart
    figure = parse_figure(image, maps, best, confidence=[1.0, 0.05], scale=1.0).astype(int)
    photo_rows = (figure[:, :30] == 128).all((1, 2))  # the input panel's rows: the photo, plain grey
    pose = figure[photo_rows, 2 * (30 + 4) : 2 * (30 + 4) + 30]  # the third panel
    assert pose.shape[0] == 40
    sure, unsure = np.abs(pose[:, 4:13] - 128).sum(), np.abs(pose[:, 18:27] - 128).sum()
    assert sure > 2 * unsure > 0


def test_the_parse_command_writes_the_uncertainty_and_a_report_figure(tmp_path):
    import json

    import cv2
    import numpy as np

    from torchparse.cli import parse_main
    from torchparse.data import SyntheticFigures

    image = SyntheticFigures(1, seed=0, image_size=(150, 120))[0].image
    cv2.imwrite(str(tmp_path / "photo.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    assert (
        parse_main([str(tmp_path / "photo.png"), "--out", str(out), "--pretrained", "parse", "--max-people", "1"]) == 0
    )
    record = json.loads((out / "photo.json").read_text())
    confidences = [part["confidence"] for part in record["parts"]]
    assert all(0 <= c <= 1 for c in confidences) and len(confidences) == 10
    assert abs(record["mean_confidence"] - np.mean(confidences)) < 1e-6
    assert record["entropy"] > 0 and isinstance(record["low_confidence"], bool) and "uncertainty" in record
    picture = cv2.imread(str(out / "photo_parse.png"))
    assert picture.shape[0] > 400 and picture.shape[1] > 4 * 400 * 120 / 150  # enlarged to 400 pixels tall
    assert (
        parse_main(
            [str(tmp_path / "photo.png"), "--out", str(out), "--scale", "1", "--samples", "0", "--max-people", "1"]
        )
        == 0
    )
    small = cv2.imread(str(out / "photo_parse.png"))
    assert small.shape[1] == 3 * 120 + 2 * 4  # three panels at the photo's size, no samples panel
    with pytest.raises(SystemExit, match="--scale"):
        parse_main([str(tmp_path / "photo.png"), "--out", str(out), "--scale", "0"])


@pytest.mark.parametrize("iterations", [0, 1])
def test_a_parse_runs_no_downward_pass_for_its_final_pose(monkeypatch, iterations):
    """The final iteration's marginals are computed when first read: a parse read for its pose,
    log Z and samples alone (the parse command's JSON) runs the downward pass only for the
    iterations before it (their colour models), and reading them afterwards gives the very
    marginals of a parse that reads them at once."""
    parser = toy_parser()
    image = SyntheticFigures(1, image_size=(24, 20), part_tree=parser.edge_model.tree)[0].image
    eager = parser([image], iterations)[-1].marginals
    calls = {"downward": 0}
    real = passing.downward
    monkeypatch.setattr(
        "torchparse.core.distribution.downward",
        lambda *a: calls.__setitem__("downward", calls["downward"] + 1) or real(*a),
    )
    final = parser([image], iterations)[-1]
    _ = final.argmax, final.log_partition, final.distribution.sample(2)
    assert calls["downward"] == iterations
    assert torch.equal(final.marginals, eager) and calls["downward"] == iterations + 1
