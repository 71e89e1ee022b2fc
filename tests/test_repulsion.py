"""Repulsion between symmetric parts and the repelled MAP, against enumeration on tiny trees."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import DEVICES, enumerate_poses

import torchparse as tp
from torchparse.parsing.pose import part_axes

LEGS = dict(parents=[-1, 0, 0], sizes=[(2, 1), (2, 1), (2, 1)])


def legs_crf(T: int = 4, seed: int = 0, dtype=torch.float64, device="cpu") -> tp.TreeCRF:
    """A torso with two legs (a symmetric pair) and random pairwise weights."""
    sk = tp.Skeleton(["torso", "left", "right"], LEGS["parents"], LEGS["sizes"], [("left", "right")])
    crf = tp.TreeCRF(sk, in_channels=1, num_orientations=T, num_bins=5, bin_size=1)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in crf.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return crf.to(device=device, dtype=dtype)


def both_legs_drawn_to_one_place(T: int, H: int, W: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Random unaries ``(1, 3, T, H, W)`` with one state both legs like best."""
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(1, 3, T, H, W, generator=g, dtype=dtype)
    t, y, x = (int(torch.randint(n, (1,), generator=g)) for n in (T, H, W))
    phi[0, 1:, t, y, x] += 4.0
    return phi


def brute_force(d: tp.PoseDistribution) -> tuple[torch.Tensor, torch.Tensor]:
    """Every pose of one image and its tree score."""
    _, K, T, H, W = d.unaries.shape
    poses = enumerate_poses(K, T, H, W).to(d.unaries.device)
    return poses, tp.PoseDistribution(d.unaries.expand(len(poses), -1, -1, -1, -1), d.pairwise).score(poses)


def test_far_ends_follow_the_decoders_axes():
    lengths = (3.0, 2.5, 4.0)
    rep = tp.Repulsion(((1, 2),), lengths)
    poses = torch.tensor([[[0, 2, 3], [1, 4, 1], [5, 0, 2]]])
    ends = rep.far_ends(poses, num_orientations=6)  # grid cells (y, x)
    axes = part_axes(poses.numpy(), [v * 2 for v in lengths], num_orientations=6, stride=2)  # pixels (x, y)
    assert np.allclose(ends.numpy()[..., ::-1] * 2, axes[..., 1, :])


def test_meetings_use_the_mean_length_of_the_pair_and_reach():
    rep = tp.Repulsion(((1, 2),), (4.0, 2.0, 4.0), reach=0.5)  # meet within 0.5 * (2 + 4) / 2 = 1.5 cells
    poses = torch.tensor([[0, 0, 0], [0, 5, 5], [0, 3, 5]]).repeat(3, 1, 1)  # both ends at (7, 5)
    poses[1, 2, 2] = 6  # the right leg's end one cell over: meets
    poses[2, 2, 2] = 7  # two cells over: apart
    assert rep.meetings(poses, 4)[:, 0].tolist() == [True, True, False]


def test_repulsion_checks_its_settings():
    with pytest.raises(ValueError, match="two different parts"):
        tp.Repulsion(((1, 1),), (2.0, 2.0))
    with pytest.raises(ValueError, match="two different parts"):
        tp.Repulsion(((0, 2),), (2.0, 2.0))
    with pytest.raises(ValueError, match="lengths must be positive"):
        tp.Repulsion(((0, 1),), (2.0, 0.0))
    with pytest.raises(ValueError, match="weight must be positive"):
        tp.Repulsion(((0, 1),), (2.0, 2.0), weight=0.0)
    with pytest.raises(ValueError, match=r"poses must have shape \(\.\.\., 2, 3\)"):
        tp.Repulsion(((0, 1),), (2.0, 2.0)).meetings(torch.zeros(1, 3, 3, dtype=torch.long), 4)


def test_keep_off_bans_exactly_the_states_whose_end_is_near():
    rep = tp.Repulsion(((1, 2),), (2.0, 3.0, 3.0), exclusion=0.6)
    end = torch.tensor([[4.0, 3.5]], dtype=torch.float64)
    banned = rep.keep_off(3.0, end, (6, 7, 8))
    states = torch.stack(torch.meshgrid(*(torch.arange(n) for n in (6, 7, 8)), indexing="ij"), -1).reshape(-1, 3)
    poses = torch.zeros(len(states), 3, 3, dtype=torch.long)
    poses[:, 1] = states
    far = rep.far_ends(poses, 6)[:, 1]
    expected = ((far - end).norm(dim=-1) < 0.6 * 3.0).reshape(6, 7, 8)
    assert banned.shape == (1, 6, 7, 8) and torch.equal(banned[0], expected) and expected.any()


def best_of_constrained_maps(d: tp.PoseDistribution, rep: tp.Repulsion) -> tuple[torch.Tensor, torch.Tensor]:
    """By enumeration: the plain MAP, and the best under the objective of it and the two MAPs
    with one leg banned near the other's end."""
    poses, scores = brute_force(d)
    plain = poses[scores.argmax()][None]
    candidates = [plain]
    _, _, T, H, W = d.unaries.shape
    if rep.meetings(plain, T).any():
        ends = rep.far_ends(plain, T)
        for moved, fixed in ((1, 2), (2, 1)):
            banned = rep.keep_off(rep.lengths[moved], ends[:, fixed], (T, H, W))[0]
            t, y, x = poses[:, moved].unbind(-1)
            candidates.append(poses[scores.masked_fill(banned[t, y, x], -math.inf).argmax()][None])
    values = torch.cat([rep.objective(d, c) for c in candidates])
    return plain, values.max()


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_repelled_map_is_the_best_of_the_exact_constrained_maps(seed, dtype):
    T, H, W = 4, 4, 4
    crf = legs_crf(T, seed, dtype)
    rep = tp.Repulsion(crf.skeleton.symmetric_pairs, (2.0, 2.0, 2.0), weight=3.0, reach=0.6, exclusion=0.6)
    d = crf.distribution(both_legs_drawn_to_one_place(T, H, W, seed, dtype))
    plain, best = best_of_constrained_maps(d, rep)
    found = tp.repelled_argmax(d, rep)
    assert torch.equal(d.argmax, plain)
    assert torch.isclose(rep.objective(d, found)[0], best.to(dtype))
    assert rep.objective(d, found)[0] >= rep.objective(d, plain)[0]


def test_the_search_moves_a_leg_off_the_other_and_leaves_a_pose_that_keeps_them_apart():
    T, H, W = 4, 4, 4
    moved = unmoved = 0
    for seed in range(10):
        crf = legs_crf(T, seed)
        rep = tp.Repulsion(crf.skeleton.symmetric_pairs, (2.0, 2.0, 2.0), weight=3.0, reach=0.6, exclusion=0.6)
        d = crf.distribution(both_legs_drawn_to_one_place(T, H, W, seed))
        found = tp.repelled_argmax(d, rep)
        if rep.meetings(d.argmax, T).any():
            moved += int(not torch.equal(found, d.argmax))
        else:
            unmoved += 1
            assert torch.equal(found, d.argmax)  # nothing meets: the plain MAP, untouched
    assert moved >= 3  # the tiny cases do exercise the search


@pytest.mark.parametrize("device", DEVICES)
def test_a_batch_is_searched_image_by_image(device):
    T, H, W = 4, 5, 4
    crf = legs_crf(T, 3, device=device)
    rep = tp.Repulsion(crf.skeleton.symmetric_pairs, (2.0, 2.0, 2.0), weight=2.0)
    phi = torch.cat([both_legs_drawn_to_one_place(T, H, W, seed) for seed in range(4)]).to(device)
    together = tp.repelled_argmax(crf.distribution(phi), rep)
    alone = torch.cat([tp.repelled_argmax(crf.distribution(phi[i : i + 1]), rep) for i in range(4)])
    assert together.device.type == torch.device(device).type and torch.equal(together, alone)


def test_the_parser_keeps_its_repulsion_through_a_checkpoint():
    parser = tp.pretrained("people")
    assert parser.repulsion is not None  # the shipped people model keeps its limbs apart
    rebuilt = tp.IterativeParser.from_checkpoint(parser.checkpoint())
    assert rebuilt.repulsion == parser.repulsion
    plain = tp.IterativeParser(parser.edge_model, parser.region_model, parser.iterations, parser.features)
    assert "repulsion" not in plain.checkpoint()["parser"] and plain.repulsion is None
    with pytest.raises(ValueError, match="part lengths"):
        tp.IterativeParser(parser.edge_model, parser.region_model, 1, repulsion=tp.Repulsion(((0, 1),), (1.0, 1.0)))


def test_parse_results_read_the_repelled_map_of_their_distribution():
    parser = tp.pretrained("people")
    image = np.random.default_rng(0).integers(0, 256, (160, 120, 3), dtype=np.uint8)
    for final in (parser([image])[-1], parser([image], iterations=0)[-1]):
        assert torch.equal(final.map_poses, tp.repelled_argmax(final.distribution, parser.repulsion))
    plain = tp.IterativeParser(parser.edge_model, parser.region_model, parser.iterations, parser.features)
    final = plain([image])[-1]
    assert torch.equal(final.map_poses, final.distribution.argmax)


def test_export_sets_or_drops_the_repulsion_and_the_mirror_test(tmp_path):
    from importlib import resources

    from torchparse.cli import export_main

    shipped = str(resources.files("torchparse").joinpath("weights", "people.pt"))
    out = tmp_path / "people.pt"
    cases = [
        (["--no-repulsion", "--mirror-test", "off"], None, False),
        (["--repulsion", "3", "0.4", "0.6", "--mirror-test", "on"], (3.0, 0.4, 0.6), True),
        (["--no-repulsion"], None, True),  # the checkpoint's own mirror test
        ([], (2.0, 0.25, 0.5), True),  # the checkpoint's own
    ]
    for given, expected, mirror in cases:
        assert export_main([shipped, str(out), *given]) == 0
        parser = tp.IterativeParser.from_checkpoint(torch.load(out, weights_only=True))
        got = (
            None
            if parser.repulsion is None
            else (parser.repulsion.weight, parser.repulsion.reach, parser.repulsion.exclusion)
        )
        assert got == expected and parser.mirror_test == mirror
    with pytest.raises(SystemExit, match="contradict"):
        export_main([shipped, str(tmp_path / "x.pt"), "--repulsion", "2", "0.3", "0.7", "--no-repulsion"])
    with pytest.raises(SystemExit, match="--repulsion: the repulsion weight must be positive"):
        export_main([shipped, str(tmp_path / "x.pt"), "--repulsion", "0", "0.3", "0.7"])
    assert not (tmp_path / "x.pt").exists()


def test_an_infinite_weight_rules_out_meeting_poses_without_nan():
    T, H, W = 4, 4, 4
    crf = legs_crf(T, 1)
    rep = tp.Repulsion(crf.skeleton.symmetric_pairs, (2.0, 2.0, 2.0), weight=math.inf, reach=0.6, exclusion=0.6)
    d = crf.distribution(both_legs_drawn_to_one_place(T, H, W, 1))
    poses, scores = brute_force(d)
    values = rep.objective(tp.PoseDistribution(d.unaries.expand(len(poses), -1, -1, -1, -1), d.pairwise), poses)
    meets = rep.meetings(poses, T)[:, 0]
    assert not values.isnan().any() and meets.any() and (~meets).any()
    assert torch.equal(values[~meets], scores[~meets]) and bool((values[meets] == -math.inf).all())
    found = tp.repelled_argmax(d, rep)
    assert not rep.meetings(found, T).any()
