"""The confidences of torchparse.evaluation.calibration: the sample-based probability of a stick
being right by strict PCP against brute-force enumeration of every pose of the toy model, the
calibration maps, the reliability figures and where a calibration is stored."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import brute_force, brute_marginals, enumerate_poses, make_crf

from torchparse.evaluation.calibration import (
    Calibration,
    PCPConfidence,
    PlattMap,
    calibration_path,
    expected_calibration_error,
    file_digest,
    load_calibration,
    pcp_confidence,
    posterior_pcp_confidence,
    reliability,
    sticks_of,
)
from torchparse.evaluation.metrics import strict_pcp
from torchparse.evaluation.viz import reliability_diagram
from torchparse.testing import toy_model, toy_parser


def _random_posterior(dtype: torch.dtype, seed: int):
    model = toy_model().to(dtype)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.6)
    features = torch.randn(1, 1, 12, 10, generator=g, dtype=dtype)
    with torch.no_grad():
        return model, model.posterior(features, [(12, 10)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("fraction", [0.5, 1.0])
def test_sample_estimate_matches_enumeration(dtype, seed, fraction):
    model, posterior = _random_posterior(dtype, seed)
    sticks = sticks_of(model.tree)
    _, k, t, h, w = posterior.marginals.shape
    poses = enumerate_poses(k, t, h, w)  # every pose, (N, K, 3)
    # every pose's score from the definition, phi_0 + phi_1 + psi_1, normalised over all of them
    phi = posterior.unaries[0].double()
    score = (
        phi[0][poses[:, 0, 0], poses[:, 0, 1], poses[:, 0, 2]] + phi[1][poses[:, 1, 0], poses[:, 1, 1], poses[:, 1, 2]]
    )
    score = score + posterior.pairwise.score(1, poses[:, 1], poses[:, 0]).double()
    prob = torch.softmax(score.detach(), 0).numpy()  # exact P(L | I) of each pose
    assert abs(prob.sum() - 1) < 1e-3
    predicted = model.decode(posterior.argmax)  # (1, J, 2)
    truth = model.decode(poses)  # (N, J, 2): each pose as the true one
    correct, _ = strict_pcp(np.broadcast_to(predicted, truth.shape), truth, sticks)
    exact_parts = (prob[:, None] * correct).sum(0)
    exact_person = (prob * (correct.sum(1) >= np.ceil(fraction * len(sticks) - 1e-9))).sum()
    n = 4000
    drawn = posterior.sample(n, torch.Generator().manual_seed(seed))
    sample_joints = model.decode(drawn.flatten(0, 1)).reshape(n, 1, -1, 2)
    got = pcp_confidence(predicted, sample_joints, sticks, fraction)
    # five standard errors of a mean of n Bernoulli draws
    tolerance = 5 * np.sqrt(np.maximum(exact_parts * (1 - exact_parts), 0.01) / n)
    assert np.all(np.abs(got.parts[0] - exact_parts) <= tolerance), (got.parts, exact_parts)
    assert abs(got.person[0] - exact_person) <= 5 * np.sqrt(max(exact_person * (1 - exact_person), 0.01) / n)
    # the case is not trivial: neither stick is certain
    assert np.all((exact_parts > 0.02) & (exact_parts < 0.98)), exact_parts


def test_posterior_pcp_confidence_uses_the_results_samples():
    parser = toy_parser()
    image = np.random.default_rng(0).integers(0, 255, (24, 20, 3), dtype=np.uint8)
    final = parser([image], num_samples=30, generator=torch.Generator().manual_seed(0))[-1]
    got = posterior_pcp_confidence(final, 30)
    want = pcp_confidence(final.joints, final.sample_joints, sticks_of(parser.edge_model.tree))
    assert np.array_equal(got.parts, want.parts) and got.num_samples == 30
    fresh = posterior_pcp_confidence(final, 40, torch.Generator().manual_seed(1))  # more than it holds: drawn
    assert fresh.num_samples == 40
    with pytest.raises(ValueError, match="num_samples"):
        posterior_pcp_confidence(final, 0)


def test_pcp_confidence_of_certain_and_impossible_poses():
    pose = np.array([[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]])
    sticks = sticks_of(toy_model().tree)
    same = pcp_confidence(pose, np.repeat(pose[None], 5, 0), sticks)
    far = pcp_confidence(pose, np.repeat(pose[None] + 50, 5, 0), sticks)
    assert same.parts.tolist() == [[1.0, 1.0]] and same.person.tolist() == [1.0]
    assert far.parts.tolist() == [[0.0, 0.0]] and far.person.tolist() == [0.0]
    with pytest.raises(ValueError, match="sample_joints"):
        pcp_confidence(pose, pose, sticks)
    with pytest.raises(ValueError, match="fraction"):
        pcp_confidence(pose, pose[None], sticks, fraction=0.0)


def test_ece_and_reliability_by_hand():
    conf = np.array([0.05, 0.15, 0.55, 0.95, 1.0])
    hit = np.array([0, 1, 1, 1, 0], bool)
    table = reliability(conf, hit, bins=2)
    assert table["count"].tolist() == [2, 3]
    ece = expected_calibration_error(conf, hit, bins=2)
    assert ece == pytest.approx((2 * abs(0.5 - 0.1) + 3 * abs(2 / 3 - 2.5 / 3)) / 5)
    masked = expected_calibration_error(conf, hit, valid=np.array([1, 1, 0, 0, 0], bool), bins=2)
    assert masked == pytest.approx(0.4)
    with pytest.raises(ValueError, match="probabilities"):
        reliability([1.5], [True])


@pytest.mark.parametrize("slope, offset", [(0.5, -0.3), (1.6, 0.4)])
def test_platt_map_recovers_a_logistic_truth(slope, offset):
    rng = np.random.default_rng(0)
    raw = rng.uniform(0.01, 0.99, 20000)
    truth = PlattMap(slope, offset)(raw)
    hit = rng.uniform(size=raw.shape) < truth
    fitted = PlattMap.fit(raw, hit, prior=0.0)
    assert fitted.slope == pytest.approx(slope, abs=0.1) and fitted.offset == pytest.approx(offset, abs=0.1)
    assert expected_calibration_error(fitted(raw), hit) < expected_calibration_error(raw, hit)
    pulled = PlattMap.fit(raw[:20], hit[:20], prior=1e6)  # an overwhelming prior keeps the identity
    assert pulled.slope == pytest.approx(1.0, abs=1e-3) and pulled.offset == pytest.approx(0.0, abs=1e-3)


def test_calibration_is_stored_beside_its_weights_and_refused_for_others(tmp_path):
    weights = tmp_path / "model.pt"
    weights.write_bytes(b"some weights")
    cal = Calibration(
        {"body": PlattMap(0.7, 0.1), "tail": PlattMap()}, PlattMap(0.9), 0.35, weights_sha256=file_digest(weights)
    )
    cal.save(calibration_path(weights))
    assert json.loads(calibration_path(weights).read_text())["flag_threshold"] == 0.35
    assert load_calibration(weights) == cal
    weights.write_bytes(b"other weights")
    assert load_calibration(weights) is None
    raw = PCPConfidence(np.array([[0.2, 0.9]]), np.array([0.5]))
    out = cal(raw, ["body", "tail"])
    assert out.parts[0, 1] == pytest.approx(0.9) and out.parts[0, 0] == pytest.approx(PlattMap(0.7, 0.1)(0.2))
    with pytest.raises(ValueError, match="stick names"):
        cal(raw, ["body"])


def test_reliability_diagram_draws_every_panel():
    conf = np.linspace(0, 1, 40)
    panels = {f"p{i}": {"raw": (conf, conf > 0.5, None), "calibrated": (conf, conf > 0.3, None)} for i in range(5)}
    image = reliability_diagram(panels, panel_size=60, columns=2)
    assert image.dtype == np.uint8 and image.shape[2] == 3
    assert image.shape[1] == 2 * (60 + 30) and image.shape[0] == 3 * (60 + 18 + 28 + 8)
    assert (image != 255).any(axis=2).mean() > 0.05  # something is drawn
    with pytest.raises(ValueError, match="empty"):
        reliability_diagram({})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("temperature", [0.5, 2.0])
def test_tempered_posterior_matches_enumeration(dtype, temperature):
    crf = make_crf("chain", T=2, dtype=dtype, seed=3)
    features = torch.randn(1, 2, 3, 3, generator=torch.Generator().manual_seed(0), dtype=dtype)
    poses, scores = brute_force(crf, features)
    with torch.no_grad():
        d = crf(features)
        tempered = d.tempered(temperature)
        want = brute_marginals(poses, scores.double() / temperature, tempered.marginals.shape[1:])
        torch.testing.assert_close(tempered.marginals[0].double(), want, atol=1e-5, rtol=1e-4)
        want_log_z = torch.logsumexp(scores.double() / temperature, 0)
        torch.testing.assert_close(tempered.log_partition[0].double(), want_log_z, atol=1e-4, rtol=1e-5)
        assert torch.equal(tempered.argmax, d.argmax) and d.tempered(1.0) is d
    with pytest.raises(ValueError, match="temperature"):
        d.tempered(0.0)


def test_the_parse_command_writes_calibrated_confidences(tmp_path):
    import cv2

    from torchparse.cli import parse_main
    from torchparse.data import SyntheticFigures
    from torchparse.parsing.pretrained import pretrained_path

    calibration = load_calibration(pretrained_path("people"))
    assert calibration is not None and calibration.temperature > 0  # shipped and fitted for these weights
    image = SyntheticFigures(1, seed=0, image_size=(150, 120))[0].image
    cv2.imwrite(str(tmp_path / "photo.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert parse_main([str(tmp_path / "photo.png"), "--out", str(tmp_path / "out"), "--samples", "0"]) == 0
    record = json.loads((tmp_path / "out" / "photo.json").read_text())
    confidences = np.array([part["confidence"] for part in record["parts"]])
    assert ((confidences >= 0) & (confidences <= 1)).all() and 0 <= record["person_confidence"] <= 1
    assert record["low_confidence"] == bool(confidences.mean() < calibration.flag_threshold)
    assert f"temperature {calibration.temperature:g}, calibrated on" in record["uncertainty"]
