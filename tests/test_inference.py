"""Inference against brute-force enumeration of every pose, on tiny trees."""

from __future__ import annotations

import pytest
import torch
from helpers import DEVICES, brute_force, brute_marginals, make_crf

from torchparse import LogSemiring, MaxSemiring
from torchparse.core.passing import _unravel, descend, downward, upward

# tree, T, stride, feature (H, W), num_bins, bin_size, angle_bin_size
CASES = [
    ("chain", 1, 1, (3, 3), 3, 1, 1),
    ("chain", 3, 1, (3, 3), 3, 1, 1),
    ("chain", 4, 2, (5, 6), 3, 1, 2),
    ("star", 1, 1, (3, 3), 1, 2, 1),
    ("star", 3, 2, (4, 3), 3, 1, 3),
    ("branch", 1, 2, (6, 5), 3, 1, 1),
    ("branch", 3, 1, (2, 2), 1, 1, 1),
    ("branch", 4, 1, (2, 2), 3, 1, 1),
]
IDS = [f"{c[0]}-T{c[1]}-s{c[2]}-{c[3][0]}x{c[3][1]}-bins{c[4]}x{c[5]}-ab{c[6]}" for c in CASES]


def _setup(case, seed=0, device="cpu", dtype=torch.float64, with_unary=False):
    tree, T, stride, (H, W), nb, bs, ab = case
    crf = make_crf(
        tree,
        T,
        stride,
        num_bins=nb,
        bin_size=bs,
        angle_bin_size=ab,
        seed=seed,
        device=device,
        dtype=dtype,
        mu_scale=0.6,
    )
    g = torch.Generator().manual_seed(seed + 100)
    feats = torch.randn(2, 2, H, W, generator=g, dtype=dtype).to(device)
    unary = None
    if with_unary:
        Hs, Ws = crf.grid_size(H, W)
        unary = torch.randn(2, crf.num_parts, T, Hs, Ws, generator=g, dtype=dtype).to(device)
        unary[unary < -1.2] = float("-inf")  # forbidden states
    return crf, feats, unary


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("with_unary", [False, True], ids=["features", "plus-unary"])
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_partition_and_marginals_match_enumeration(case, with_unary, device):
    crf, feats, unary = _setup(case, device=device, with_unary=with_unary)
    out = crf(feats, unary)
    for b in range(2):
        u = None if unary is None else unary[b : b + 1]
        poses, scores = brute_force(crf, feats[b : b + 1], u)
        assert torch.isfinite(scores).any() and not torch.isfinite(scores).all(), "case should have a support limit"
        logz = torch.logsumexp(scores, 0)
        torch.testing.assert_close(out.log_partition[b], logz, rtol=1e-10, atol=1e-10)
        brute = brute_marginals(poses, scores, out.marginals.shape[1:])
        torch.testing.assert_close(out.marginals[b], brute, rtol=0, atol=1e-10)
        assert (out.marginals[b][brute == 0] == 0).all(), "an impossible state got mass"
        torch.testing.assert_close(crf.log_partition(feats[b : b + 1], u)[0], logz, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_map_is_the_best_enumerated_pose(case):
    crf, feats, unary = _setup(case, seed=1, with_unary=True)
    best = crf.map(feats, unary)
    assert best.shape == (2, crf.num_parts, 3) and best.dtype == torch.long
    for b in range(2):
        poses, scores = brute_force(crf, feats[b : b + 1], unary[b : b + 1])
        top = scores.max()
        got = crf.score(feats[b : b + 1], best[b : b + 1], unary[b : b + 1])[0]
        torch.testing.assert_close(got, top, rtol=1e-12, atol=1e-12)
        if (scores > top - 1e-9).sum() == 1:  # unique maximiser: the pose itself must match
            assert torch.equal(best[b], poses[scores.argmax()])


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_log_prob_normalises_over_the_support(case):
    crf, feats, unary = _setup(case, seed=2, with_unary=True)
    poses, scores = brute_force(crf, feats[:1], unary[:1])
    lp = torch.cat(
        [
            crf.log_prob(feats[:1].expand(len(c), -1, -1, -1), c, unary[:1].expand(len(c), -1, -1, -1, -1))
            for c in poses.split(4096)
        ]
    )
    torch.testing.assert_close(torch.logsumexp(lp, 0), torch.zeros((), dtype=lp.dtype), atol=1e-10, rtol=0)
    assert (lp[torch.isfinite(lp)] <= 1e-12).all()
    assert torch.equal(torch.isfinite(lp), torch.isfinite(scores))


def _chi_square_pvalue(counts: torch.Tensor, expected: torch.Tensor) -> float:
    """Pearson chi-square p-value, cells with expected count < 5 pooled into one."""
    small = expected < 5
    obs = torch.cat([counts[~small], counts[small].sum().reshape(1)])
    exp = torch.cat([expected[~small], expected[small].sum().reshape(1)])
    keep = exp > 0
    obs, exp = obs[keep], exp[keep]
    stat = ((obs - exp) ** 2 / exp).sum()
    dof = torch.tensor(float(len(obs) - 1), dtype=torch.float64)
    return float(torch.special.gammaincc(dof / 2, stat / 2))


@pytest.mark.parametrize("case", [CASES[1], CASES[2], CASES[4], CASES[6]], ids=[IDS[1], IDS[2], IDS[4], IDS[6]])
def test_samples_follow_the_joint_distribution(case):
    crf, feats, unary = _setup(case, seed=3, with_unary=True)
    n = 30000
    gen = torch.Generator().manual_seed(1234)
    samples = crf.sample(feats, n, unary, generator=gen)
    assert samples.shape == (n, 2, crf.num_parts, 3) and samples.dtype == torch.long
    for b in range(2):
        poses, scores = brute_force(crf, feats[b : b + 1], unary[b : b + 1])
        s = samples[:, b]
        assert torch.isfinite(
            crf.score(feats[b : b + 1].expand(n, -1, -1, -1), s, unary[b : b + 1].expand(n, -1, -1, -1, -1))
        ).all()
        # joint cell index of every enumerated pose and every sample
        _, K, T, H, W = unary.shape
        radix = torch.tensor([T * H * W] * K).cumprod(0) // (T * H * W)

        def cell(p, H=H, W=W, radix=radix):
            return ((p[..., 0] * H + p[..., 1]) * W + p[..., 2]) @ radix

        order = torch.argsort(cell(poses))
        expected = (scores - torch.logsumexp(scores, 0)).exp()[order] * n
        counts = torch.zeros_like(expected)
        pos = torch.searchsorted(cell(poses)[order], cell(s))
        counts.index_add_(0, pos, torch.ones(n, dtype=counts.dtype))
        assert _chi_square_pvalue(counts, expected) > 1e-3


def _descend_per_query(beliefs, pairwise, semiring, n, generator, roots=None):
    """The descent by its definition: every query's conditional of its own, one draw each."""
    root = beliefs[pairwise.root]
    batch_size = root.shape[0]
    if roots is None:
        flat = semiring.select(root.flatten(1), n, generator).t().reshape(-1)
        root_states = _unravel(flat, root.shape[1:])
    else:
        n, root_states = roots.shape[0], roots.reshape(-1, 3)
    batch = torch.arange(batch_size).repeat(n)
    states = [root_states] * pairwise.num_parts
    for i in pairwise.order[1:]:
        scores, origin = pairwise.conditional(i, beliefs[i], batch, states[pairwise.parents[i]])
        local = _unravel(semiring.select(scores.flatten(1), 1, generator)[:, 0], scores.shape[1:])
        states[i] = local + torch.cat([torch.zeros_like(origin[:, :1]), origin], 1)
    return torch.stack(states, 1).reshape(n, batch_size, pairwise.num_parts, 3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", [CASES[2], CASES[4], CASES[5]], ids=[IDS[2], IDS[4], IDS[5]])
def test_descent_shares_conditionals_and_draws_what_each_query_would(case, dtype):
    """Samples (and best poses from given roots) that repeat a parent's state share its
    conditional: the same poses, bit for bit, as a conditional per query from the same generator."""
    crf, feats, unary = _setup(case, seed=2, dtype=dtype, with_unary=True)
    phi, pairwise = crf.unaries(feats, unary), crf.pairwise()
    beliefs, _ = upward(phi, pairwise, LogSemiring)
    shared = descend(beliefs, pairwise, LogSemiring, 400, torch.Generator().manual_seed(5))
    plain = _descend_per_query(beliefs, pairwise, LogSemiring, 400, torch.Generator().manual_seed(5))
    assert torch.equal(shared, plain)
    assert len(torch.unique(shared[:, 0, pairwise.root], dim=0)) < 400, "the case should repeat root states"
    best, _ = upward(phi, pairwise, MaxSemiring)
    roots = shared[:, :, pairwise.root]
    backtracked = descend(best, pairwise, MaxSemiring, roots=roots)
    assert torch.equal(backtracked, _descend_per_query(best, pairwise, MaxSemiring, 0, None, roots))


def test_sampling_is_reproducible_with_a_generator():
    crf, feats, unary = _setup(CASES[2], with_unary=True)
    a = crf.sample(feats, 50, unary, generator=torch.Generator().manual_seed(7))
    b = crf.sample(feats, 50, unary, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_downward_marginals_equal_gradient_of_log_partition(case):
    """The CRF identity d log Z / d unary = marginals, with marginals from the explicit downward pass."""
    crf, feats, unary = _setup(case, seed=4, with_unary=True)
    unary = unary.clone().requires_grad_(True)
    out = crf(feats, unary)
    (grad,) = torch.autograd.grad(out.log_partition.sum(), unary)
    torch.testing.assert_close(grad, out.marginals.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.marginals.sum((2, 3, 4)), torch.ones(2, crf.num_parts, dtype=grad.dtype))


@pytest.mark.parametrize("case", [CASES[2], CASES[4], CASES[5]], ids=[IDS[2], IDS[4], IDS[5]])
def test_every_part_carries_the_same_partition_function(case):
    """Unnormalised beliefs of every part sum to Z: catches a mis-scaled downward message."""
    crf, feats, unary = _setup(case, seed=5, with_unary=True)
    phi = crf.unaries(feats, unary)
    pairwise = crf.pairwise()
    beliefs, messages = upward(phi, pairwise, LogSemiring)
    outside = downward(phi, messages, pairwise, LogSemiring)
    log_z = crf.distribution(phi).log_partition
    for b, o in zip(beliefs, outside, strict=True):
        torch.testing.assert_close(torch.logsumexp((b + o).flatten(1), 1), log_z, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_batch_equals_one_image_at_a_time(device):
    crf, feats, unary = _setup(CASES[4], seed=6, device=device, with_unary=True)
    out = crf(feats, unary)
    best = crf.map(feats, unary)
    for b in range(2):
        one = crf(feats[b : b + 1], unary[b : b + 1])
        torch.testing.assert_close(one.log_partition[0], out.log_partition[b], rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(one.marginals[0], out.marginals[b], rtol=1e-13, atol=1e-13)
        assert torch.equal(crf.map(feats[b : b + 1], unary[b : b + 1])[0], best[b])


@pytest.mark.parametrize("method", ["direct", "fft"])
def test_part_channels_read_only_their_own_features(method):
    """By FFT each part's own channels are transformed: parts 1 and 2, and 0 and 3, share a reach
    but not their channels."""
    crf = make_crf("branch", 3, num_bins=3, part_channels=[[0], [1, 2], [2], [0, 1]], C=3, unary_method=method)
    assert crf.filter_bank.reach(1) == crf.filter_bank.reach(2) and crf.filter_bank.reach(0) == crf.filter_bank.reach(3)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(1, 3, 3, 3, generator=g, dtype=torch.float64)
    assert crf.filter_bank.filters[1].shape[0] == 2
    out = crf(feats)
    _poses, scores = brute_force(crf, feats)
    torch.testing.assert_close(out.log_partition[0], torch.logsumexp(scores, 0), rtol=1e-10, atol=1e-10)
    changed = feats.clone()
    changed[:, 0] += 5.0  # channel 0 feeds parts 0 and 3 only
    phi, phi2 = crf.unaries(feats), crf.unaries(changed)
    assert not torch.allclose(phi[:, 0], phi2[:, 0]) and not torch.allclose(phi[:, 3], phi2[:, 3])
    torch.testing.assert_close(phi[:, 1:3], phi2[:, 1:3])
    direct = make_crf("branch", 3, num_bins=3, part_channels=[[0], [1, 2], [2], [0, 1]], C=3, unary_method="direct")
    torch.testing.assert_close(phi, direct.unaries(feats), rtol=1e-10, atol=1e-10)


def test_no_supported_pose_gives_minus_inf_and_no_nan():
    crf = make_crf("chain", 3, num_bins=1, mu_scale=0.0)
    with torch.no_grad():
        crf.parts[1].set_mean_offset((10.0, 0.0))  # the child can never be 10 cells away on a 3x3 grid
    feats = torch.randn(1, 2, 3, 3, dtype=torch.float64)
    out = crf(feats)
    assert out.log_partition[0] == float("-inf")
    assert not out.marginals.isnan().any() and (out.marginals == 0).all()
    assert crf.score(feats, crf.map(feats))[0] == float("-inf")
    with pytest.raises(ValueError, match="no pose is supported"):
        crf.sample(feats, 3)


def test_kept_message_stages_follow_every_change_of_the_parameters():
    """Without a gradient the parts keep their message stages; any change to an offset weight,
    a mean offset, the dtype or the device must rebuild them (compared with fresh ones)."""
    crf = make_crf("branch", 4, num_bins=3, bin_size=2)
    with torch.no_grad():
        phi = crf.unaries(torch.randn(1, 2, 7, 6, dtype=torch.float64))

    def both() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            kept = crf.distribution(phi).log_partition
            crf.cache.clear()  # built anew
            return kept, crf.distribution(phi).log_partition

    kept, fresh = both()
    torch.testing.assert_close(kept, fresh, rtol=0, atol=0)
    part = crf.parts[2]
    assert "pairwise" in crf.cache, "stages were not kept under no_grad"
    with torch.no_grad():
        part.alpha_x[0] += 2.0
    changed, fresh = both()
    torch.testing.assert_close(changed, fresh, rtol=0, atol=0)
    assert not torch.equal(changed, kept)
    part.set_mean_offset(part.mu + torch.tensor([1.0, 0.0], dtype=part.mu.dtype))
    moved, fresh = both()
    torch.testing.assert_close(moved, fresh, rtol=0, atol=0)
    assert not torch.equal(moved, changed)
    crf.float()
    with torch.no_grad():
        assert crf.distribution(phi.float()).log_partition.dtype == torch.float32


def test_stages_and_spectra_kept_under_inference_mode_do_not_reach_autograd():
    """Kept under inference_mode, they are inference tensors; a later training step with frozen
    offset weights and filters (a gradient only for an additive unary) must not use them."""
    crf = make_crf("branch", 4, num_bins=3, bin_size=2, unary_method="fft")
    feats = torch.randn(1, 2, 9, 8, dtype=torch.float64)
    with torch.inference_mode():
        crf(feats)  # keeps stages and filter spectra
    crf.requires_grad_(False)
    unary = torch.zeros(1, 4, 4, 9, 8, dtype=torch.float64, requires_grad=True)
    crf(feats, unary).log_partition.sum().backward()
    assert unary.grad is not None and bool(torch.isfinite(unary.grad).all())
