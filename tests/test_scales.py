"""The scale as a latent variable: ScaleMixture against brute force over scales and poses, its
gradient, and ScaleSearch on a PARSE photo resized by 0.5 .. 8."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import brute_force, brute_marginals, make_crf

import torchparse as tp

PARSE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "PARSE"
SIZES = [(3, 3), (4, 3), (3, 4)]  # three scales, three grids


def _mixture(dtype=torch.float64, seed=0):
    crf = make_crf("chain", T=2, C=2, seed=seed, dtype=dtype)
    g = torch.Generator().manual_seed(seed + 1)
    feats = [torch.randn(1, 2, h, w, generator=g, dtype=dtype) for h, w in SIZES]
    log_weights = torch.randn(len(SIZES), generator=g, dtype=dtype)
    return crf, feats, log_weights, tp.ScaleMixture([crf(f) for f in feats], log_weights)


def _brute(crf, feats, log_weights):
    """Every (scale, pose) with its joint score ``log w_s + score_s(L)``."""
    return [(poses, scores + log_weights[s]) for s, (poses, scores) in enumerate(brute_force(crf, f) for f in feats)]


def _tolerance(dtype):
    return {"rtol": 1e-9, "atol": 1e-9} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-5}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_partition_scale_posterior_and_map_equal_brute_force(dtype):
    crf, feats, log_weights, mix = _mixture(dtype)
    joint = _brute(crf, feats, log_weights)
    log_z = torch.logsumexp(torch.cat([scores for _, scores in joint]), 0)
    tol = _tolerance(dtype)
    torch.testing.assert_close(mix.log_partition[0], log_z, **tol)
    posterior = torch.stack([torch.logsumexp(scores, 0) - log_z for _, scores in joint]).exp()
    torch.testing.assert_close(mix.scale_posterior[0], posterior, **tol)
    torch.testing.assert_close(mix.scale_posterior.sum(), torch.tensor(1.0, dtype=dtype), **tol)
    best = max(range(len(joint)), key=lambda s: float(joint[s][1].max()))
    assert mix.argmax.shape == (1, 3, 4) and mix.argmax.dtype == torch.long
    scale, pose = mix.split(mix.argmax)
    assert int(scale) == best and torch.equal(pose[0], joint[best][0][joint[best][1].argmax()])
    assert torch.equal(mix.mode, mix.argmax)
    torch.testing.assert_close(mix.max_score[0], joint[best][1].max(), **tol)
    torch.testing.assert_close(mix.log_prob(mix.argmax), mix.max_score - mix.log_partition, **tol)
    # the pair forms of one release: the old argmax, sample and log_prob(scales, poses)
    old_scale, old_pose = mix.map_scale_and_pose
    assert torch.equal(old_scale, scale) and torch.equal(old_pose, pose)
    assert torch.equal(mix.log_prob(scale, pose), mix.log_prob(mix.argmax))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_prob_of_every_scale_and_pose_is_its_brute_force_probability(dtype):
    """Every (s, L) of every scale, poses that lie off another scale's grid among them."""
    crf, feats, log_weights, mix = _mixture(dtype, seed=7)
    joint = _brute(crf, feats, log_weights)
    log_z = torch.logsumexp(torch.cat([scores for _, scores in joint]), 0)
    for s, (poses, scores) in enumerate(joint):
        value = mix.join(torch.full((len(poses), 1), s), poses[:, None])  # (N, 1, K, 4): a sample shape (N,)
        torch.testing.assert_close(mix.log_prob(value)[:, 0], scores - log_z, **_tolerance(dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_marginals_are_the_scale_weighted_marginals_and_the_entropy_is_exact(dtype):
    crf, feats, log_weights, mix = _mixture(dtype, seed=3)
    joint = _brute(crf, feats, log_weights)
    log_z = torch.logsumexp(torch.cat([scores for _, scores in joint]), 0)
    tol = _tolerance(dtype)
    entropy = 0.0
    assert isinstance(mix.marginals, tuple) and len(mix.marginals) == len(SIZES)
    for s, (poses, scores) in enumerate(joint):
        shape = (3, 2, *SIZES[s])
        weight = (torch.logsumexp(scores, 0) - log_z).exp()
        torch.testing.assert_close(mix.marginals[s][0], brute_marginals(poses, scores, shape) * weight, **tol)
        p = (scores - log_z).double().exp()
        entropy -= float((p * torch.where(p > 0, (scores - log_z).double(), torch.zeros_like(p))).sum())
    per_part = sum(m[0].sum((1, 2, 3)) for m in mix.marginals)
    torch.testing.assert_close(per_part, torch.ones(3, dtype=dtype), **tol)
    assert math.isclose(float(mix.entropy[0].detach()), entropy, rel_tol=tol["rtol"] * 10)
    assert torch.equal(mix.entropy(), mix.entropy) and type(mix.entropy()) is torch.Tensor


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_samples_draw_the_scale_from_its_posterior_and_the_pose_from_that_scale(dtype):
    crf, feats, log_weights, mix = _mixture(dtype, seed=5)
    drawn = mix.sample(4000, torch.Generator().manual_seed(0))
    assert drawn.shape == (4000, 1, 3, 4) and drawn.dtype == torch.long
    scales, poses = mix.split(drawn)
    assert bool((drawn[..., 0] == scales[..., None]).all())  # one scale for every part of a draw
    frequency = torch.bincount(scales[:, 0], minlength=3).double() / 4000
    assert torch.allclose(frequency, mix.scale_posterior[0].double(), atol=0.03)
    for s, (h, w) in enumerate(SIZES):  # each pose lies on its own scale's grid
        mine = poses[scales[:, 0] == s, 0]
        assert bool((mine[..., 1] < h).all() and (mine[..., 2] < w).all())
        assert torch.isfinite(mix.members[s].score(mine[:1])).all()
    # each part's frequency at each (s, state) against the brute-force P(l_i, s | I)
    joint = _brute(crf, feats, log_weights)
    log_z = torch.logsumexp(torch.cat([scores for _, scores in joint]), 0)
    for s, (pose_set, scores) in enumerate(joint):
        shape = (3, 2, *SIZES[s])
        weight = (torch.logsumexp(scores, 0) - log_z).exp()
        expected = (brute_marginals(pose_set, scores, shape) * weight).double()
        mine = poses[scales[:, 0] == s, 0]
        counts = torch.zeros(shape, dtype=torch.float64)
        for k in range(3):
            counts[k].index_put_(tuple(mine[:, k].T), torch.ones(len(mine), dtype=torch.float64), accumulate=True)
        assert float((counts / 4000 - expected).abs().max()) < 0.03
    # the pair form of one release, and sample shapes
    old_scales, old_poses = mix.sample_scales_and_poses(5, torch.Generator().manual_seed(1))
    again = mix.sample(5, torch.Generator().manual_seed(1))
    assert torch.equal(mix.join(old_scales, old_poses), again)
    assert mix.sample().shape == (1, 3, 4) and mix.sample((2, 3)).shape == (2, 3, 1, 3, 4)


def test_log_partition_gradient_over_scales_passes_gradcheck():
    crf = make_crf("chain", T=2, C=1, seed=2)
    log_weights = torch.tensor([-0.3, 0.2], dtype=torch.float64)

    def log_z(a, b):
        return tp.ScaleMixture([crf(a), crf(b)], log_weights).log_partition

    a = torch.randn(1, 1, 3, 2, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, 1, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(log_z, (a, b))


def test_bad_mixtures_are_refused():
    crf = make_crf("chain", T=2, C=2)
    with pytest.raises(ValueError, match="ScaleMixture needs at least one member"):
        tp.ScaleMixture([], torch.zeros(0))
    with pytest.raises(TypeError, match="not a torchparse StructuredDistribution"):
        tp.ScaleMixture([object()], torch.zeros(1))
    with pytest.raises(ValueError, match=r"log_weights must be \(S,\) or \(B, S\) with S = 1"):
        tp.ScaleMixture([crf(torch.zeros(1, 2, 3, 3, dtype=torch.float64))], torch.zeros(2))


def test_the_pyramid_covers_the_asked_heights_and_a_known_height_is_one_scale():
    """The pyramid: the model's own height times powers of the spacing, within the range asked,
    so that a photo whose person is of the model's own size is searched at its own scale."""
    search = tp.ScaleSearch(tp.pretrained("people"), heights=(0.25, 1.0), scales_per_octave=1)
    own = search.reference_height
    assert [h / own for h in search.person_heights((800, 600))] == [4.0, 2.0]  # 200 .. 800 px asked
    wider = tp.ScaleSearch(tp.pretrained("people"), heights=(0.2, 1.0), scales_per_octave=1)
    assert [h / own for h in wider.person_heights((560, 400))] == [4.0, 2.0, 1.0]  # 112 .. 560 px
    narrow = tp.ScaleSearch(tp.pretrained("people"), heights=(0.9, 1.0))
    assert narrow.person_heights((220, 150)) == [220.0]  # none of the pyramid in 198 .. 220 px: its top
    assert search.person_heights((800, 600), person_height=310) == [310.0]
    with pytest.raises(ValueError, match="smaller than the 68 px this model can parse"):
        search.person_heights((60, 40))
    found = search(np.zeros((200, 150, 3), np.uint8), person_height=140, iterations=0)
    assert found.scale_posterior.tolist() == [[1.0]] and found.map_axes.shape == (1, 10, 2, 2)
    assert found.axes is found.map_axes and found.joints.shape == (1, 14, 2) and found.map_joints is found.joints
    again = pickle.loads(pickle.dumps(found))  # the values, without the distribution
    assert again.distribution is None and again.scale_posterior.tolist() == [[1.0]]
    assert torch.equal(again.map_scale, found.map_scale) and (again.joints == found.joints).all()
    torch.testing.assert_close(again.parse_maps, found.parse_maps, rtol=0, atol=0)


def test_the_cascade_reparses_the_scales_most_probable_under_the_edge_model():
    """With ``reparse_scales=k`` the region model re-parses the k scales the edge model alone
    finds most probable; the others get weight 0, and among the kept ones the posterior is the
    full search's, renormalised."""
    photo = np.random.default_rng(0).integers(0, 256, (240, 160, 3), dtype=np.uint8)
    parser = tp.pretrained("people")
    full = tp.ScaleSearch(parser, reparse_scales=None)(photo, iterations=1, num_samples=4)
    edge = tp.ScaleSearch(parser, reparse_scales=None)(photo, iterations=0)
    generator = torch.Generator().manual_seed(0)
    # the first pass: the edge model's own; over the pyramid alone (see the refinement's test)
    search = tp.ScaleSearch(parser, reparse_scales=2, mirror_first_pass=True, refine=False)
    cascade = search(photo, iterations=1, num_samples=40, generator=generator)
    assert len(full.person_heights) == 4 and full.reparsed.tolist() == [0, 1, 2, 3]
    assert full.edge_scale_posterior is None
    kept = cascade.reparsed
    assert kept.tolist() == sorted(edge.scale_posterior[0].topk(2).indices.tolist())
    torch.testing.assert_close(cascade.edge_scale_posterior, edge.scale_posterior.double(), rtol=1e-4, atol=1e-6)
    posterior = cascade.scale_posterior[0]
    dropped = [s for s in range(4) if s not in kept.tolist()]
    assert float(posterior[dropped].abs().sum()) == 0.0 and math.isclose(float(posterior.sum()), 1.0, rel_tol=1e-6)
    full_kept = full.scale_posterior[0, kept]
    torch.testing.assert_close(posterior[kept], full_kept / full_kept.sum())
    assert int(cascade.map_scale[0]) in kept.tolist() and set(cascade.sample_scales.flatten().tolist()) <= set(
        kept.tolist()
    )
    assert cascade.samples.shape == (40, 1, 10, 4) and cascade.sample_joints.shape == (40, 1, 14, 2)
    assert cascade.parse_maps.shape == full.parse_maps.shape and cascade.confidence.shape == (1, 10)
    assert isinstance(cascade, tp.ParseResult) and isinstance(cascade.distribution, tp.ScaleMixture)
    with pytest.raises(ValueError, match="reparse_scales must be >= 1"):
        tp.ScaleSearch(parser, reparse_scales=0)


def test_a_model_without_re_parses_is_a_cascade_too():
    """At ``iterations=0`` the first pass's log Z at every scale picks the scales parsed whole
    (the MAP, the samples, the entropy and the maps): with ``mirror_first_pass`` it is the model
    itself, and over the scales kept the posterior is the full search's, renormalised; by default
    it reads the photo's own responses (the scales kept are parsed with the mirror average)."""
    photo = np.random.default_rng(1).integers(0, 256, (240, 160, 3), dtype=np.uint8)
    parser = tp.pretrained("people")
    assert parser.mirror_test
    full = tp.ScaleSearch(parser, reparse_scales=None)(photo, iterations=0, entropy=True)
    search = tp.ScaleSearch(parser, reparse_scales=2, mirror_first_pass=True, refine=False)
    cascade = search(photo, iterations=0, entropy=True)
    kept = cascade.reparsed
    assert full.reparsed.tolist() == [0, 1, 2, 3] and full.edge_scale_posterior is None
    assert kept.tolist() == sorted(full.scale_posterior[0].topk(2).indices.tolist())
    torch.testing.assert_close(cascade.edge_scale_posterior, full.scale_posterior.double(), rtol=1e-4, atol=1e-6)
    full_kept = full.scale_posterior[0, kept]
    torch.testing.assert_close(cascade.scale_posterior[0, kept], full_kept / full_kept.sum())
    best = int(full.map_scale[0])
    assert best in kept.tolist() and int(cascade.map_scale[0]) == best
    np.testing.assert_allclose(cascade.joints, full.joints, atol=1e-4)

    default = tp.ScaleSearch(parser, reparse_scales=2, refine=False)(photo, iterations=0)
    parser.mirror_test = False
    try:
        plain = tp.ScaleSearch(parser, reparse_scales=None)(photo, iterations=0)
    finally:
        parser.mirror_test = True
    torch.testing.assert_close(default.edge_scale_posterior, plain.scale_posterior.double(), rtol=1e-4, atol=1e-6)
    kept = default.reparsed  # the scales kept are parsed with the mirror average, as the full search's
    assert kept.tolist() == sorted(plain.scale_posterior[0].topk(2).indices.tolist())
    full_kept = full.scale_posterior[0, kept]
    torch.testing.assert_close(default.scale_posterior[0, kept], full_kept / full_kept.sum())


def test_the_refinement_scores_the_scales_half_a_step_either_side_of_the_best():
    """With ``refine`` the first pass also scores the two heights half a step of the pyramid
    either side of its best: over the heights it scored, its posterior is that of a search at
    twice the pyramid's resolution, renormalised, and the scale kept is the best of them."""
    photo = np.random.default_rng(2).integers(0, 256, (300, 200, 3), dtype=np.uint8)
    parser = tp.pretrained("people")
    coarse = tp.ScaleSearch(parser, reparse_scales=None, mirror_first_pass=True)
    fine = tp.ScaleSearch(parser, reparse_scales=None, mirror_first_pass=True, scales_per_octave=4)
    refined = tp.ScaleSearch(parser, mirror_first_pass=True)(photo, iterations=0)
    pyramid = coarse.person_heights(photo.shape[:2])
    best = pyramid[int(coarse(photo, iterations=0).scale_posterior[0].argmax())]  # by log Z
    heights = refined.person_heights.tolist()
    expected = sorted({*pyramid, *(h for h in (best * 2**0.25, best / 2**0.25) if 68.01 <= h <= 300)}, reverse=True)
    np.testing.assert_allclose(heights, expected, rtol=1e-6)
    assert len(heights) > len(pyramid)  # (noise: its best is the smallest person, one neighbour in range)
    full = fine(photo, iterations=0)
    scored = [int(np.argmin(np.abs(full.person_heights.numpy() - h))) for h in heights]
    np.testing.assert_allclose(full.person_heights[scored].numpy(), heights, rtol=1e-5)
    within = full.scale_posterior[0, scored].double()
    torch.testing.assert_close(refined.edge_scale_posterior[0], within / within.sum(), rtol=1e-4, atol=1e-6)
    assert int(refined.reparsed[0]) == int(refined.edge_scale_posterior[0].argmax())
    assert math.isclose(float(refined.scale_posterior[0].sum()), 1.0, rel_tol=1e-6)
    alone = coarse(photo, person_height=heights[int(refined.reparsed[0])], iterations=0)
    np.testing.assert_allclose(refined.joints, alone.joints, atol=1e-4)  # the scale kept, parsed whole


@pytest.mark.skipif(not PARSE_DIR.is_dir(), reason=f"PARSE not found at {PARSE_DIR}")
def test_a_parse_photo_enlarged_two_to_eight_times_gives_the_same_pose():
    import cv2

    example = tp.data.ParseDataset(PARSE_DIR, "test")[1]  # im0102
    photo = example.image
    height = float(np.ptp(example.joints[:, 1]))
    search = tp.ScaleSearch(tp.pretrained("people"))
    original = search(photo, iterations=0)
    # not smaller: at half size the height the original's search prefers (136 px of the photo with the shipped
    # weights, 114 px with the previous ones) is at or below the model's limit of 68 px (max_upsampling), where
    # the half-size search has no scale below or at most one, so the two searches cannot be compared
    for factor in (2, 4, 8):
        size = (round(photo.shape[1] * factor), round(photo.shape[0] * factor))
        resized = cv2.resize(photo, size, interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)
        found = search(resized, iterations=0)
        assert math.isclose(float(found.scale_posterior.sum()), 1.0, rel_tol=1e-5)
        back = (found.joints[0] + 0.5) / np.array([size[0] / photo.shape[1], size[1] / photo.shape[0]]) - 0.5
        # the median joint: resampling may flip one ambiguous limb (im0102's right arm at x2), not the pose
        error = np.median(np.linalg.norm(back - original.joints[0], axis=1))
        assert error < 0.05 * height, f"x{factor}: joints {error:.1f} px from the original's ({height:.0f} px person)"
        picked = float(found.person_heights[found.map_scale[0]]) / factor
        assert math.isclose(picked, float(original.person_heights[original.map_scale[0]]), rel_tol=0.2)


def test_the_parse_command_searches_scales_of_a_large_photo_and_says_their_posterior(tmp_path):
    import json

    from torchparse.cli import parse_main

    photo = np.zeros((400, 260, 3), np.uint8)  # taller than 2.5 figure heights: searched by default
    photo[60:340, 100:160] = 200
    import cv2

    cv2.imwrite(str(tmp_path / "tall.png"), photo)
    # one colour re-parse: the cascade re-parses the scales the edge model's posterior chose
    options = ["--heights", "0.5", "1.0", "--max-people", "1", "--iterations", "1"]
    assert parse_main([str(tmp_path / "tall.png"), "--out", str(tmp_path / "out"), *options]) == 0
    record = json.loads((tmp_path / "out" / "tall.json").read_text())
    heights = [s["person_height"] for s in record["scales"]]
    # the pyramid (272, 385 px) and the refinement half a step either side of its best, within 200 .. 400 px
    assert (
        heights == sorted(heights, reverse=True) and heights[-1] >= 200 and heights[0] <= 400 and len(heights) in (3, 4)
    )
    assert math.isclose(sum(s["posterior"] for s in record["scales"]), 1.0, rel_tol=1e-5)
    assert math.isclose(sum(s["edge_posterior"] for s in record["scales"]), 1.0, rel_tol=1e-5)
    assert [s["reparsed"] for s in record["scales"]].count(True) == 1  # the default cascade
    assert record["person_height"] in heights and len(record["parts"]) == 10
    assert all(0 <= c["confidence"] <= 1 for c in record["parts"]) and record["entropy"] > 0
    assert (tmp_path / "out" / "tall_parse.png").exists()


def test_search_scales_and_the_command_line_default_to_the_search_s_own_cascade():
    import argparse
    import inspect

    from torchparse.cli.common import add_scale_search_options

    own = inspect.signature(tp.ScaleSearch).parameters["reparse_scales"].default
    assert inspect.signature(tp.IterativeParser.search_scales).parameters["reparse_scales"].default == own
    p = argparse.ArgumentParser()
    add_scale_search_options(p)
    assert p.parse_args([]).reparse_scales == own


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_the_scale_search_on_cuda_gives_the_cpu_s_posterior_and_scales():
    import copy

    photo = np.random.default_rng(1).integers(0, 256, (240, 160, 3), dtype=np.uint8)
    truth = np.stack([np.full(14, 80.0), np.linspace(40.0, 200.0, 14)], 1)
    parser = tp.pretrained("people")
    options = {"iterations": 1, "num_samples": 3, "joints": truth, "entropy": True}
    cpu = tp.ScaleSearch(parser)(photo, generator=torch.Generator().manual_seed(0), **options)
    on_gpu = tp.ScaleSearch(copy.deepcopy(parser).to("cuda"))
    gpu = on_gpu(photo, generator=torch.Generator("cuda").manual_seed(0), **options)
    assert gpu.reparsed.tolist() == cpu.reparsed.tolist() and gpu.map_scale.tolist() == cpu.map_scale.tolist()
    torch.testing.assert_close(gpu.edge_scale_posterior, cpu.edge_scale_posterior, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(gpu.scale_posterior.cpu(), cpu.scale_posterior, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(gpu.log_partition.cpu(), cpu.log_partition, rtol=1e-4, atol=1e-3)
    assert math.isclose(float(gpu.log_prob[0]), float(cpu.log_prob[0]), rel_tol=1e-3, abs_tol=1e-2)
    assert gpu.sample_joints.shape == (3, 1, 14, 2) and gpu.parse_maps.device.type == "cpu"
