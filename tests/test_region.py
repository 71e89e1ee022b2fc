"""Region models: parse maps, colour models, label images, the region model, latent parts, the parser."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from helpers import brute_force, make_crf

import torchparse as tp
from torchparse.core import passing
from torchparse.core.semiring import MaxSemiring
from torchparse.data import SyntheticFigures
from torchparse.learning.learn import prepare
from torchparse.parsing.model import PoseModel, RegionModel, clamp_unary
from torchparse.parsing.parser import IterativeParser
from torchparse.parsing.pose import PartTree, fit_geometry
from torchparse.parsing.region import (
    ColourSettings,
    colour_codes,
    colour_models,
    label_images,
    parse_maps,
    part_groups,
    part_masks,
)
from torchparse.unary.features import EdgeFeatures


def _crf(T: int, stride: int) -> tp.TreeCRF:
    skeleton = tp.Skeleton(["a", "b", "c"], [-1, 0, 0], [(5, 3), (4, 2), (3, 3)])
    return tp.TreeCRF(skeleton, 1, T, stride).double()


def _rendered(marginals: torch.Tensor, crf: tp.TreeCRF, size: tuple[int, int]) -> torch.Tensor:
    """Eq. 7 by brute force: paste every state's rectangle, weighted by its probability."""
    B, K, T, Hg, Wg = marginals.shape
    out = torch.zeros(B, K, *size, dtype=marginals.dtype)
    for k, mask in enumerate(part_masks(crf)):
        ay, ax = crf.filter_bank.rotators[k].anchor
        hc, wc = mask.shape[-2:]
        for b in range(B):
            for t in range(T):
                for y in range(Hg):
                    for x in range(Wg):
                        top, left = crf.stride * y - ay, crf.stride * x - ax
                        for r in range(hc):
                            for c in range(wc):
                                if 0 <= top + r < size[0] and 0 <= left + c < size[1]:
                                    out[b, k, top + r, left + c] += marginals[b, k, t, y, x] * mask[t, r, c]
    return out


@pytest.mark.parametrize(
    "T, stride, size", [(4, 1, (7, 6)), (3, 2, (9, 8)), (4, 2, (9, 8)), (6, 3, (10, 11)), (2, 4, (13, 9))]
)
def test_parse_maps_equal_a_brute_force_sum_of_rendered_rectangles(T, stride, size):
    crf = _crf(T, stride)
    grid = crf.grid_size(*size)
    g = torch.Generator().manual_seed(T)
    logits = torch.randn(2, 3, T * grid[0] * grid[1], generator=g, dtype=torch.float64)
    marginals = logits.softmax(-1).view(2, 3, T, *grid)
    maps = parse_maps(marginals, crf, size)
    torch.testing.assert_close(maps, _rendered(marginals, crf, size))
    assert maps.min() >= 0 and maps.max() <= 1


def test_part_masks_are_the_part_rectangles():
    crf = _crf(4, 1)
    for rot, mask in zip(crf.filter_bank.rotators, part_masks(crf), strict=True):
        h, w = rot.size
        ay, ax = rot.anchor
        upright = torch.zeros_like(mask[0])
        upright[ay : ay + h, ax - w // 2 : ax - w // 2 + w] = 1  # theta = 0 points down the image
        torch.testing.assert_close(mask[0], upright)
        # a quarter turn counter-clockwise points the part along +x
        across = torch.zeros_like(mask[1])
        across[ay - (w - 1 - w // 2) : ay + w // 2 + 1, ax : ax + h] = 1
        torch.testing.assert_close(mask[1], across)


def test_symmetric_parts_share_a_colour_model():
    skeleton = tp.Skeleton.human10()
    groups = part_groups(skeleton)
    assert groups == [0, 1, 2, 3, 2, 3, 4, 5, 4, 5]
    for a, b in skeleton.symmetric_pairs:
        assert groups[a] == groups[b]


def test_colour_histograms_weight_pixels_by_the_parse():
    codes = torch.tensor([[[0, 1], [1, 2]]])
    maps = torch.tensor([[[[1.0, 0.5], [0.0, 0.0]]]])
    settings = ColourSettings(bins=2, prior=1e-6, soft=False)
    models = colour_models(codes, maps, [0], settings)
    fg = np.array([1.0, 0.5, 0, 0, 0, 0, 0, 0]) / 1.5
    bg = np.array([0.0, 1.5, 1.0, 0, 0, 0, 0, 0]) / 2.5
    np.testing.assert_allclose(models.foreground[0, 0].numpy(), fg, atol=1e-6)
    np.testing.assert_allclose(models.background[0, 0].numpy(), bg, atol=1e-6)
    valid = torch.tensor([[[True, True], [True, False]]])
    labels = label_images(codes, colour_models(codes, maps, [0], settings, valid), settings, valid)
    assert labels.tolist() == [[[[1.0, 0.0], [0.0, 0.0]]]]
    soft = label_images(codes, models, ColourSettings(bins=2, prior=1e-6, soft=True, clip=3.0))
    assert soft[0, 0, 0, 0] == pytest.approx(3.0) and soft[0, 0, 1, 1] == pytest.approx(-3.0)


def test_colour_codes_quantise_rgb():
    image = torch.tensor([[[[0, 255]], [[31, 32]], [[128, 127]]]], dtype=torch.uint8)  # (1, 3, 1, 2)
    assert colour_codes(image, 8).tolist() == [[[0 * 64 + 0 * 8 + 4, 7 * 64 + 1 * 8 + 3]]]
    with pytest.raises(ValueError, match="RGB"):
        colour_codes(image[:, :2], 8)


def test_colour_models_recover_the_known_colours_of_synthetic_figures():
    """With the true poses as the parse, every part group's most likely colour is its paint."""
    tree = PartTree.human10()
    data = SyntheticFigures(3, seed=4, image_size=(120, 100), clutter=6, noise=0.0, textures=("flat",))
    examples = list(data)
    joints = np.stack([e.joints for e in examples])
    geometry = fit_geometry(tree, joints, None, 24, 1)
    model = PoseModel(tree, geometry, 24, 1).double()
    sizes = [e.image.shape[:2] for e in examples]
    poses, _ = model.encode(joints, None, sizes)
    grid = model.crf.grid_size(*sizes[0])
    onehot = torch.zeros(3, len(tree), 24, *grid, dtype=torch.float64)
    for b in range(3):
        for k in range(len(tree)):
            onehot[b, k, poses[b, k, 0], poses[b, k, 1], poses[b, k, 2]] = 1
    maps = parse_maps(onehot, model.crf, sizes[0])
    rgb = torch.stack([torch.from_numpy(e.image).permute(2, 0, 1) for e in examples])
    settings = ColourSettings(soft=False)
    codes = colour_codes(rgb, settings.bins)
    groups = part_groups(model.crf.skeleton)
    models = colour_models(codes, maps, groups, settings)
    labels = label_images(codes, models, settings)
    for b, example in enumerate(examples):
        paint = colour_codes(torch.from_numpy(example.meta["colours"]).T[None, :, :, None], settings.bins)[0, :, 0]
        for k, g in enumerate(groups):
            assert int(models.foreground[b, g].argmax()) == int(paint[k])
            inside = maps[b, k] > 0.99
            assert float(labels[b, g][inside].mean()) > 0.7  # the part itself is labelled foreground
        far = maps[b].amax(0) == 0
        assert float(labels[b][:, far].mean()) < 0.15  # most of the background is not


@pytest.mark.parametrize("known", [[True, False, True], [False, True, False], [True, True, True]])
def test_latent_parts_are_marginalised_exactly(known):
    crf = make_crf("chain", 3, C=1)
    features = torch.randn(1, 1, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    poses, scores = brute_force(crf, features)
    truth = poses[17][None]
    mask = torch.tensor(known)[None]
    phi = crf.unaries(features)
    clamped = crf.distribution(phi + clamp_unary(phi, truth, mask)).log_partition
    log_p = clamped - crf.distribution(phi).log_partition
    match = (poses[:, mask[0]] == truth[:, mask[0]]).all(-1).all(-1)
    expected = torch.logsumexp(scores[match], 0) - torch.logsumexp(scores, 0)
    torch.testing.assert_close(log_p[0], expected)


def _tiny_models(dtype=torch.float64):
    tree = PartTree.human10()
    data = list(SyntheticFigures(4, seed=3, image_size=(40, 36), clutter=2))
    joints = np.stack([e.joints for e in data])
    edge = PoseModel(tree, fit_geometry(tree, joints, None, 4, 4), 4, 4).to(dtype)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in edge.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.3)
    return edge, RegionModel(edge).to(dtype), data


def test_the_region_model_starts_as_the_edge_model():
    edge, region, data = _tiny_models()
    feats = torch.stack([EdgeFeatures()(e.image) for e in data]).double()
    labels = torch.rand(len(data), region.num_groups, *feats.shape[-2:], dtype=torch.float64)
    sizes = [tuple(feats.shape[-2:])] * len(data)
    both = torch.cat([feats, labels], 1)
    torch.testing.assert_close(region.unaries(both, sizes), edge.unaries(feats, sizes))
    with torch.no_grad():
        region.crf.filter_bank.filters[3].add_(0.1)
    assert not torch.allclose(region.unaries(both, sizes), edge.unaries(feats, sizes))
    assert not any(p.requires_grad for p in region.edge_model.parameters())
    with pytest.raises(ValueError, match="C_e \\+ G"):
        region.unaries(feats, sizes)


def test_region_unaries_without_gradients_equal_the_differentiable_ones():
    """Without gradients the weighted edge responses are added in place (no product map)."""
    _, region, data = _tiny_models()
    feats = torch.stack([EdgeFeatures()(e.image) for e in data[:2]]).double()
    labels = torch.rand(2, region.num_groups, *feats.shape[-2:], dtype=torch.float64)
    both = torch.cat([feats, labels], 1)
    sizes = [tuple(feats.shape[-2:]), (feats.shape[-2] - 5, feats.shape[-1] - 3)]  # one padded image
    with torch.no_grad():
        region.edge_weight.copy_(torch.linspace(0.5, 1.5, 10, dtype=torch.float64))
        edge_phi = region.edge_model.crf.unaries(feats)
    grid = edge_phi.shape[-2:]
    unary = torch.randn(2, 10, region.num_orientations, *grid, dtype=torch.float64)
    with torch.inference_mode():
        fast = region.unaries(both, sizes, unary, edge_unaries=edge_phi)
    slow = region.unaries(both.clone().requires_grad_(), sizes, unary, edge_unaries=edge_phi)
    assert slow.requires_grad
    torch.testing.assert_close(fast, slow.detach(), rtol=1e-12, atol=1e-12)
    assert torch.isinf(fast[1, :, :, -1]).all() and torch.isfinite(fast[0]).all()
    # the edge responses count with their weights, not once each
    plain = region.crf.unaries(labels, unary + region.support(sizes, tuple(feats.shape[-2:])))
    inside = torch.isfinite(plain)
    weighted = (region.edge_weight.view(1, -1, 1, 1, 1) * edge_phi).expand_as(fast)
    torch.testing.assert_close((fast - plain)[inside], weighted[inside])


def test_region_model_gradients_gradcheck():
    _, region, data = _tiny_models()
    feats = torch.stack([EdgeFeatures()(e.image) for e in data[:2]]).double()
    labels = (torch.rand(2, region.num_groups, *feats.shape[-2:], dtype=torch.float64) > 0.5).double()
    sizes = [tuple(feats.shape[-2:])] * 2
    poses, known = region.encode(np.stack([e.joints for e in data[:2]]), None, sizes)
    known[0, 4] = False  # one latent part

    def nll(patch):
        lab = labels.clone()
        lab[:, :, 10:12, 10:11] = patch
        return region.nll(torch.cat([feats, lab], 1), poses, sizes, known=known)

    patch = torch.rand(2, region.num_groups, 2, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(nll, (patch,))
    # the edge-feature weights: autograd against central differences
    with torch.no_grad():
        region.edge_weight.copy_(torch.linspace(0.5, 1.5, 10, dtype=torch.float64))
    both = torch.cat([feats, labels], 1)
    region.nll(both, poses, sizes, known=known).sum().backward()
    eps = 1e-6
    for k in (0, 4, 9):
        with torch.no_grad():
            region.edge_weight[k] += eps
            up = region.nll(both, poses, sizes, known=known).sum()
            region.edge_weight[k] -= 2 * eps
            down = region.nll(both, poses, sizes, known=known).sum()
            region.edge_weight[k] += eps
        assert float(region.edge_weight.grad[k]) == pytest.approx(float(up - down) / (2 * eps), rel=1e-5, abs=1e-7)


def test_iterative_parser_outputs_and_checkpoint_round_trip():
    edge, region, data = _tiny_models(torch.float32)
    parser = IterativeParser(edge, region, iterations=2, features=EdgeFeatures(blur=1.0))
    images = [data[0].image, data[1].image[:30, :33]]
    joints = np.stack([data[0].joints, data[1].joints.clip(0, 29)])
    out = parser(images, num_samples=5, joints=joints, generator=torch.Generator().manual_seed(0))
    assert [r.iteration for r in out] == [0, 1, 2]
    assert out[0].label_images is None and out[1].label_images.shape == (2, 6, 40, 36)
    for r in out:
        assert r.marginals.shape[:3] == (2, 10, 4)
        torch.testing.assert_close(r.marginals.sum((2, 3, 4)), torch.ones(2, 10))
        assert r.map_poses.shape == (2, 10, 3) and r.map_joints.shape == (2, 14, 2)
        assert r.samples.shape == (5, 2, 10, 3) and r.parse_maps.shape == (2, 10, 40, 36)
        assert bool((r.log_prob <= 1e-5).all()) and bool(torch.isfinite(r.log_partition).all())
        # the second image is smaller: nothing of it lies in the padding
        assert float(r.parse_maps[1, :, 30:].abs().sum()) == 0 and float(r.parse_maps[1, :, :, 33:].abs().sum()) == 0
        assert int(r.map_poses[1, :, 1].max()) * 4 < 30
    alone = parser([images[1]])
    torch.testing.assert_close(alone[2].log_partition[0], out[2].log_partition[1])
    again = IterativeParser.from_checkpoint(parser.checkpoint())
    twin = again(images)
    for a, b in zip(out, twin, strict=True):
        torch.testing.assert_close(a.log_partition, b.log_partition)
        assert torch.equal(a.map_poses, b.map_poses)
    with pytest.raises(ValueError, match="RGB"):
        parser([data[0].image[:, :, 0]])
    with pytest.raises(ValueError, match="no images"):
        parser([])


def test_parse_results_compute_the_pose_and_parse_maps_when_read_and_equal_the_direct_calls(monkeypatch):
    edge, region, data = _tiny_models(torch.float32)
    parser = IterativeParser(edge, region, iterations=2, features=EdgeFeatures(blur=1.0))
    images = [data[0].image, data[1].image[:30, :33]]
    calls = []
    real_descend = passing.descend
    monkeypatch.setattr(
        "torchparse.core.distribution.descend", lambda *args: calls.append(args[2]) or real_descend(*args)
    )
    out = parser(images)
    assert calls == []  # nothing read yet: no max-product pass has run
    final = out[-1].map_poses
    assert calls == [MaxSemiring] and torch.equal(out[-1].map_poses, final) and len(calls) == 1
    feats, _, sizes = parser.prepare(images)
    with torch.inference_mode():
        edge_phi = edge.unaries(feats, sizes)
        torch.testing.assert_close(out[0].marginals, edge.crf.distribution(edge_phi).marginals)
        assert torch.equal(out[0].map_poses, edge.crf.distribution(edge_phi).argmax)
        maps = parse_maps(out[0].marginals, edge.crf, tuple(feats.shape[-2:]))
        torch.testing.assert_close(out[0].parse_maps[0], maps[0])
        region_phi = region.unaries(torch.cat([feats, out[2].label_images], 1), sizes)
        assert torch.equal(final, region.crf.distribution(region_phi).argmax)
    assert out[0].map_joints.shape == (2, 14, 2) and "iteration=2" in repr(out[2])
    restored = pickle.loads(pickle.dumps(out[1]))  # values travel, the models behind them do not
    assert torch.equal(restored.map_poses, out[1].map_poses) and restored.map_joints.shape == (2, 14, 2)
    torch.testing.assert_close(restored.parse_maps, out[1].parse_maps)


def test_the_region_iteration_improves_on_the_edge_model_on_synthetic_figures():
    """Figures over clutter: edges alone are confused by the distractors, colour is not."""
    from torchparse.evaluation.metrics import PARSE_STICKS, strict_pcp
    from torchparse.learning.learn import TrainConfig, train
    from torchparse.parsing.parser import evaluate_parser, region_data

    torch.manual_seed(0)
    tree = PartTree.human10()
    features = EdgeFeatures("edges", 1.0)
    figures = {"image_size": (80, 64), "clutter": 12, "textures": ("flat", "noise"), "size": (0.75, 0.85)}
    train_set = prepare(list(SyntheticFigures(48, seed=1, **figures)), features, keep_images=True)
    test_set = prepare(list(SyntheticFigures(30, seed=2, **figures)), features, keep_images=True)
    edge = PoseModel(tree, fit_geometry(tree, train_set.joints, None, 8, 2), 8, 2)
    train(edge, train_set, TrainConfig(epochs=3))
    region = RegionModel(edge)
    parser = IterativeParser(edge, region, 1, features)
    train(region, region_data(parser, train_set), TrainConfig(epochs=3))
    iter0, iter1 = evaluate_parser(parser, test_set)
    pcp = [float(strict_pcp(r["joints"], test_set.joints, PARSE_STICKS)[0].mean()) for r in (iter0, iter1)]
    score = [float(-r["log_prob"].mean()) for r in (iter0, iter1)]
    # measured: PCP 29.3 % -> 42.0 %, score 43.3 -> 37.8
    assert pcp[1] > pcp[0] + 0.06, pcp
    assert score[1] < score[0] - 2, score


def test_parse_maps_and_colour_models_differentiate_after_an_inference_mode_parse():
    """Their kept spectra and group indices are made once, possibly under inference_mode; a
    later differentiated call must still work (inference tensors cannot be saved for backward)."""
    crf = make_crf("chain", 4, stride=2, num_bins=3, bin_size=1, dtype=torch.float32)
    marginals = torch.rand(1, 3, 4, 5, 4)
    codes = torch.randint(0, 8, (1, 9, 8))
    with torch.inference_mode():
        colour_models(codes, parse_maps(marginals, crf, (9, 8)), [0, 1, 0], ColourSettings(bins=2))
    marginals.requires_grad_(True)
    maps = parse_maps(marginals, crf, (9, 8))
    models = colour_models(codes, maps, [0, 1, 0], ColourSettings(bins=2))
    (models.foreground.sum() + maps.sum()).backward()
    assert marginals.grad is not None and bool(torch.isfinite(marginals.grad).all())


def test_models_train_after_parsing_under_inference_mode():
    """Fine-tuning after a parse: nothing kept by the parse (stages, spectra, masks) reaches autograd."""
    edge, region, data = _tiny_models(torch.float32)
    parser = IterativeParser(edge, region, iterations=1, features=EdgeFeatures(blur=1.0))
    images = [data[0].image, data[1].image]
    parser(images)[-1].map_poses  # noqa: B018 - read, so that the MAP pass runs
    feats, rgb, sizes = parser.prepare(images)
    joints = np.stack([data[0].joints, data[1].joints])
    poses, known = edge.encode(joints, None, sizes)
    edge.requires_grad_(True)
    edge.nll(feats, poses, sizes, known=known).sum().backward()
    assert all(p.grad is not None for p in edge.crf.parameters())
    region.edge_model.requires_grad_(False)
    with torch.no_grad():
        _, region_input = parser.region_features(feats, rgb, sizes, edge.posterior(feats, sizes).marginals, edge)
    region.nll(region_input, poses, sizes, known=known).sum().backward()
    assert region.edge_weight.grad is not None


def test_the_rectangles_spectra_are_kept_on_the_model_one_grid_per_run_of_parts_and_cleared():
    crf = _crf(4, 2)
    marginals = torch.rand(1, 3, 4, *crf.grid_size(9, 8), dtype=torch.float64)
    first = parse_maps(marginals, crf, (9, 8))
    slots = [s for s in crf.cache.slots() if s[0] == "mask spectra"]
    assert slots, "the rectangles' spectra were not kept on the model"
    assert torch.equal(parse_maps(marginals, crf, (9, 8)), first)  # from the kept spectra
    for size in ((19, 18), (31, 27), (9, 8)):  # other grids replace the values: a slot per run of parts
        parse_maps(torch.rand(1, 3, 4, *crf.grid_size(*size), dtype=torch.float64), crf, size)
        assert len([s for s in crf.cache.slots() if s[0] == "mask spectra"]) <= crf.num_parts
    tp.clear_caches(crf)
    assert len(crf.cache) == 0
    assert torch.equal(parse_maps(marginals, crf, (9, 8)), first)


def test_a_feature_module_s_coarse_parse_maps_land_on_their_own_pixels(monkeypatch):
    """With a feature module the maps are painted on its grid, whose pixel p is image pixel
    stride * p: resized to the image, a coarse cell's mass peaks at that pixel, not half a cell
    beyond, and the map covers every pixel of the image."""
    import torchparse.parsing.model as model_module

    specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
    geometry = tp.PartGeometry([8.0, 4.0], [3, 3], [(0.0, 0.0), (8.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
    tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
    model = tp.PoseModel(tree, geometry, 4, stride=4, features=tp.ConvFeatures(width=4, depth=1, stride=4))
    coarse = torch.zeros(1, 2, 5, 4)
    coarse[0, :, 2, 1] = 1.0  # a painted coarse map: one cell, at image pixel (8, 4)
    monkeypatch.setattr(model_module, "parse_maps", lambda marginals, crf, size: coarse[..., : size[0], : size[1]])
    fine = model.parse_maps(torch.zeros(1, 2, 4, 5, 4), (19, 15))
    assert fine.shape == (1, 2, 19, 15)
    assert divmod(int(fine[0, 0].argmax()), 15) == (8, 4) and float(fine[0, 0, 8, 4]) == 1.0
    assert float(fine[0, 0, 9, 4]) == 0.75 and float(fine[0, 0, 8, 7]) == 0.25
