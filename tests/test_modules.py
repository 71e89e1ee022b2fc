"""Skeletons, the built-in human, and TreeCRF as an ordinary nn.Module."""

from __future__ import annotations

import io

import pytest
import torch

import torchparse as tp


def test_human10_is_the_papers_model():
    sk = tp.Skeleton.human10()
    assert sk.names == tp.HUMAN10_NAMES and len(sk) == 10
    assert sk.root == 0 and sk.names[sk.root] == "torso"
    assert [sk.names[sk.parents[i]] for i in (1, 2, 4, 6, 8)] == ["torso"] * 5
    assert sk.parents[3] == sk.index("left_upper_arm") and sk.parents[9] == sk.index("right_upper_leg")
    perm = sk.mirror_permutation
    assert [sk.names[perm[i]] for i in range(10)] == [
        "torso",
        "head",
        "right_upper_arm",
        "right_lower_arm",
        "left_upper_arm",
        "left_lower_arm",
        "right_upper_leg",
        "right_lower_leg",
        "left_upper_leg",
        "left_lower_leg",
    ]
    assert sorted(sk.order) == list(range(10))
    for i in sk.order[1:]:
        assert sk.order.index(sk.parents[i]) < sk.order.index(i)


def test_skeleton_round_trips_and_compares():
    sk = tp.Skeleton(["a", "b", "c"], [-1, 0, 0], [(3, 2), (2, 2), (2, 2)], symmetric_pairs=[("b", "c")])
    assert tp.Skeleton.from_dict(sk.to_dict()) == sk
    assert sk.symmetric_pairs == ((1, 2),) and sk.mirror(1) == 2 and sk.mirror(0) == 0
    assert sk != tp.Skeleton(["a", "b", "c"], [-1, 0, 1], [(3, 2), (2, 2), (2, 2)])


@pytest.mark.parametrize(
    "pairs, match",
    [
        ([("b", "b")], "own mirror"),
        ([("b", "c"), ("c", "a")], "more than one"),
        ([("b", "zz")], "no part named"),
        ([(0, 7)], "outside"),
    ],
)
def test_bad_symmetric_pairs(pairs, match):
    with pytest.raises(ValueError, match=match):
        tp.Skeleton(["a", "b", "c"], [-1, 0, 0], [(1, 1)] * 3, symmetric_pairs=pairs)


def test_tree_crf_is_an_ordinary_module():
    crf = tp.TreeCRF(tp.Skeleton.human10(), in_channels=2, num_orientations=6, stride=4)
    names = {n for n, _ in crf.named_parameters()}
    assert "filter_bank.filters.0" in names and "parts.0.alpha_y" not in names  # the root has no pairwise term
    assert {"filter_bank.filters.3", "parts.3.alpha_y", "parts.3.alpha_x", "parts.3.alpha_theta"} <= names
    assert all(isinstance(p, tp.Part) for p in crf.parts)
    assert isinstance(crf.filter_bank, tp.OrientedFilterBank)
    with torch.no_grad():
        for p in crf.parameters():
            p.normal_()
        crf.parts[3].set_mean_offset((20.0, -3.0))
    buffer = io.BytesIO()
    torch.save(crf.state_dict(), buffer)
    buffer.seek(0)
    again = tp.TreeCRF(tp.Skeleton.human10(), in_channels=2, num_orientations=6, stride=4)
    again.load_state_dict(torch.load(buffer, weights_only=True))
    assert torch.equal(again.parts[3].mu, crf.parts[3].mu)
    feats = torch.rand(1, 2, 64, 48)
    torch.testing.assert_close(again(feats).log_partition, crf(feats).log_partition)
    double = crf.double()
    assert all(p.dtype == torch.float64 for p in double.parameters())
    assert double(feats.double()).log_partition.dtype == torch.float64


def test_human_model_end_to_end_on_a_realistic_map():
    torch.manual_seed(0)
    crf = tp.TreeCRF(tp.Skeleton.human10(), in_channels=1, num_orientations=12, stride=4)
    with torch.no_grad():
        for p in crf.parameters():
            p.normal_(0, 0.3)
        for i, mu in {
            1: (0, 0),
            2: (0, -12),
            3: (28, 0),
            4: (0, 12),
            5: (28, 0),
            6: (50, -8),
            7: (36, 0),
            8: (50, 8),
            9: (36, 0),
        }.items():
            crf.parts[i].set_mean_offset(mu)
    feats = (torch.rand(2, 1, 120, 100) > 0.85).float()
    out = crf(feats)
    assert out.marginals.shape == (2, 10, 12, 30, 25)
    assert torch.isfinite(out.log_partition).all()
    torch.testing.assert_close(out.marginals.sum((2, 3, 4)), torch.ones(2, 10))
    best = crf.map(feats)
    samples = crf.sample(feats, 20)
    assert samples.shape == (20, 2, 10, 3)
    best_score = crf.score(feats, best)
    for s in samples:
        assert (crf.score(feats, s) <= best_score + 1e-3).all()
    log_p = crf.log_prob(feats, best)
    assert (log_p <= 0).all() and torch.isfinite(log_p).all()
    # a layer in a larger model: gradients reach the input features
    feats.requires_grad_(True)
    crf(feats).marginals[:, 1, :, 10, 10].sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all() and feats.grad.abs().sum() > 0


def test_checkpoints_with_filters_in_the_parts_still_load():
    """State dicts written when each part held its filter (``parts.i.filter``) load into the bank."""
    crf = tp.TreeCRF(tp.Skeleton.human10(), in_channels=2, num_orientations=6, stride=4)
    with torch.no_grad():
        for p in crf.parameters():
            p.normal_()
    old = {
        (k.replace("filter_bank.filters.", "parts.") + ".filter" if k.startswith("filter_bank.filters.") else k): v
        for k, v in crf.state_dict().items()
    }
    assert "parts.4.filter" in old and not any(k.startswith("filter_bank") for k in old)
    again = tp.TreeCRF(tp.Skeleton.human10(), in_channels=2, num_orientations=6, stride=4)
    again.load_state_dict(old)
    for mine, theirs in zip(again.filter_bank.filters, crf.filter_bank.filters, strict=True):
        assert torch.equal(mine, theirs)


def test_inference_does_not_import_training():
    """Parsing an image needs the core, the unaries and the parsing pipeline, not the learning code."""
    import subprocess
    import sys

    code = (
        "import sys, torchparse, torchparse.parsing.parser, torchparse.parsing.pretrained; "
        "print(sorted(m for m in sys.modules if m.startswith(('torchparse.learning', 'torchparse.cli'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
