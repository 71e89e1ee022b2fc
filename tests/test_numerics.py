"""Extreme potentials, forbidden states, dtypes and the two unary methods."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import DEVICES, brute_force, brute_marginals, make_crf

import torchparse as tp
from torchparse.core.passing import downward, upward
from torchparse.core.semiring import DeferredChecks, MaxSemiring


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("scale", [1e2, 1e3, 1e4])
def test_float32_extreme_unaries_stay_finite_and_match_float64(scale, device):
    crf64 = make_crf("branch", 4, 1, num_bins=5, bin_size=1, mu_scale=1.0, seed=1, device=device)
    crf32 = make_crf("branch", 4, 1, num_bins=5, bin_size=1, mu_scale=1.0, seed=1, device=device, dtype=torch.float32)
    g = torch.Generator().manual_seed(11)
    feats = torch.randn(2, 2, 7, 6, generator=g, dtype=torch.float64)
    unary = (torch.randn(2, 4, 4, 7, 6, generator=g, dtype=torch.float64) * scale).to(device)
    feats = feats.to(device)
    out64 = crf64(feats, unary)
    unary32 = unary.float().requires_grad_(True)
    out32 = crf32(feats.float(), unary32)
    assert torch.isfinite(out32.log_partition).all()
    assert torch.isfinite(out32.marginals).all()
    torch.testing.assert_close(out32.marginals.sum((2, 3, 4)), torch.ones(2, 4, device=device), atol=1e-5, rtol=0)
    torch.testing.assert_close(out32.log_partition.double(), out64.log_partition, rtol=1e-6, atol=1e-3)
    # Both precisions round differently near ties; away from them the marginals agree.
    torch.testing.assert_close(out32.marginals.double(), out64.marginals, atol=2e-3, rtol=0)
    out32.log_partition.sum().backward()
    assert torch.isfinite(unary32.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in crf32.parameters() if p.grad is not None)
    best = crf32.map(feats.float(), unary32.detach())
    torch.testing.assert_close(
        crf64.score(feats, best, unary),
        crf64.score(feats, crf64.map(feats, unary), unary),
        rtol=1e-6,
        atol=scale * 1e-6,
    )


def test_large_range_uses_the_exact_path_and_stays_exact():
    """Values spanning far more than float64's exp range, checked against enumeration."""
    crf = make_crf("chain", 3, 1, num_bins=3, bin_size=1, mu_scale=0.6, seed=2)
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64)
    unary = torch.randn(1, 3, 3, 3, 3, generator=g, dtype=torch.float64) * 3e3
    out = crf(feats, unary)
    poses, scores = brute_force(crf, feats, unary)
    torch.testing.assert_close(out.log_partition[0], torch.logsumexp(scores, 0), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(
        out.marginals[0], brute_marginals(poses, scores, out.marginals.shape[1:]), atol=1e-9, rtol=0
    )


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forbidden_states_give_no_nan_values_or_gradients(dtype, device):
    crf = make_crf("star", 3, 2, num_bins=3, bin_size=1, mu_scale=0.6, seed=4, dtype=dtype, device=device)
    g = torch.Generator().manual_seed(4)
    feats = torch.randn(2, 2, 8, 8, generator=g).to(device=device, dtype=dtype)
    unary = torch.zeros(2, 4, 3, 4, 4, device=device, dtype=dtype)
    unary[:, :, :, :2] = float("-inf")  # half of every map forbidden
    unary[1, 2] = float("-inf")  # image 1: part 2 has no state at all
    unary.requires_grad_(True)
    out = crf(feats, unary)
    assert torch.isfinite(out.log_partition[0]) and out.log_partition[1] == float("-inf")
    assert not out.marginals.isnan().any() and not out.log_marginals.isnan().any()
    assert (out.marginals[0][:, :, :2] == 0).all()
    (out.log_partition[0] + (out.marginals * torch.rand_like(out.marginals)).sum()).backward()
    assert not unary.grad.isnan().any()
    for p in crf.parameters():
        assert not p.grad.isnan().any()


def _assert_same_unaries_and_gradients(crfs: dict, feats: torch.Tensor, weights: torch.Tensor) -> None:
    """Every CRF's unaries of ``feats``, and the gradients of their ``weights``-weighted sum, equal the first's."""
    results = []
    for crf in crfs.values():
        phi = crf.unaries(feats)
        (phi * weights).sum().backward()
        results.append((phi.detach(), [p.grad for p in crf.parameters()]))
    (want_phi, want_grads), *others = results
    for phi, grads in others:
        torch.testing.assert_close(phi, want_phi, rtol=1e-9, atol=1e-9)
        for got, want in zip(grads, want_grads, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("stride", [1, 2, 3, 8])
@pytest.mark.parametrize("channels", [1, 3])
def test_every_unary_method_gives_the_same_numbers_and_gradients(stride, channels):
    """direct, FFT and auto (which mixes them where the long part crosses the FFT threshold)."""
    sk = tp.Skeleton(["a", "b", "c", "d"], [-1, 0, 0, 1], [(9, 5), (6, 4), (3, 3), (34, 14)])
    g = torch.Generator().manual_seed(stride)
    crfs = {
        m: tp.TreeCRF(sk, in_channels=channels, num_orientations=6, stride=stride, unary_method=m).double()
        for m in ("direct", "fft", "auto")
    }
    with torch.no_grad():
        for p in crfs["direct"].parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    for crf in crfs.values():
        crf.load_state_dict(crfs["direct"].state_dict())
    # the long part's support boxes (about 34 x 37) are past the threshold at strides 1 and 2, not at 3 or 8
    assert [crfs["auto"].filter_bank.uses_fft(i) for i in range(4)] == [False, False, False, stride < 3]
    feats = torch.randn(2, channels, 45, 37, generator=g, dtype=torch.float64)
    weights = torch.randn(2, 4, 6, -(-45 // stride), -(-37 // stride), generator=g, dtype=torch.float64)
    _assert_same_unaries_and_gradients(crfs, feats, weights)


@pytest.mark.parametrize("stride", [1, 2])
def test_parts_sharing_a_canvas_are_correlated_together_with_the_same_numbers(stride, monkeypatch):
    """Directly correlated parts of one canvas and channels go through one conv2d (0 and 1 here;
    3 has the canvas but other channels, 2 another canvas): values and gradients as by FFT."""
    sk = tp.Skeleton(["a", "b", "c", "d"], [-1, 0, 0, 1], [(9, 5), (9, 5), (6, 4), (9, 5)])
    channels = [[0, 1], [0, 1], [1], [1, 2]]
    crfs = {m: tp.TreeCRF(sk, 3, 6, stride, part_channels=channels, unary_method=m).double() for m in ("direct", "fft")}
    g = torch.Generator().manual_seed(stride)
    with torch.no_grad():
        for p in crfs["direct"].parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    crfs["fft"].load_state_dict(crfs["direct"].state_dict())
    merged = []
    original = tp.OrientedFilterBank._direct
    monkeypatch.setattr(tp.OrientedFilterBank, "_direct", lambda self, m, *a: merged.append(m) or original(self, m, *a))
    feats = torch.randn(2, 3, 21, 17, generator=g, dtype=torch.float64)
    weights = torch.randn(2, 4, 6, -(-21 // stride), -(-17 // stride), generator=g, dtype=torch.float64)
    _assert_same_unaries_and_gradients(crfs, feats, weights)
    assert sorted(merged) == [[0, 1], [2], [3]]


def test_float32_and_float64_agree_on_ordinary_inputs():
    crf64 = make_crf("branch", 3, 2, num_bins=3, bin_size=2, mu_scale=1.0, seed=8)
    crf32 = make_crf("branch", 3, 2, num_bins=3, bin_size=2, mu_scale=1.0, seed=8, dtype=torch.float32)
    feats = torch.randn(3, 2, 12, 10, dtype=torch.float64)
    a, b = crf64(feats), crf32(feats.float())
    torch.testing.assert_close(b.log_partition.double(), a.log_partition, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.marginals.double(), a.marginals, rtol=0, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    crf = make_crf("branch", 4, 2, num_bins=3, bin_size=1, mu_scale=1.0, seed=9)
    feats = torch.randn(2, 2, 10, 10, dtype=torch.float64)
    cpu = crf(feats)
    gpu = crf.cuda()(feats.cuda())
    torch.testing.assert_close(gpu.log_partition.cpu(), cpu.log_partition)
    torch.testing.assert_close(gpu.marginals.cpu(), cpu.marginals)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_kept_filter_spectra_follow_the_filters_and_the_image_size(stride):
    """Without a gradient the FFT keeps each part's filter spectra for the next image of the same
    size; a changed filter or another size must give fresh ones (checked against conv2d)."""
    sk = tp.Skeleton(["a", "b"], [-1, 0], [(9, 5), (12, 3)])
    fft = tp.TreeCRF(sk, in_channels=2, num_orientations=4, stride=stride, unary_method="fft").double()
    direct = tp.TreeCRF(sk, in_channels=2, num_orientations=4, stride=stride, unary_method="direct").double()
    g = torch.Generator().manual_seed(stride)

    def check(feats: torch.Tensor) -> None:
        direct.load_state_dict(fft.state_dict())
        with torch.no_grad():
            torch.testing.assert_close(fft.unaries(feats), direct.unaries(feats), rtol=1e-9, atol=1e-9)

    small = torch.randn(1, 2, 13, 11, generator=g, dtype=torch.float64)  # smaller than the filter canvases
    check(small)
    assert ("spectrum", 0) in fft.filter_bank.cache, "spectra were not kept under no_grad"
    with torch.no_grad():
        fft.filter_bank.filters[1][0, 2, 1] += 3.0
    check(small)
    check(torch.randn(2, 2, 30, 21, generator=g, dtype=torch.float64))


def test_kept_filter_banks_follow_the_filters_dtype_and_device():
    """Without a gradient each part keeps its rotated filter bank; a changed filter or dtype must
    give a fresh one (checked against the filters rotated anew), and with gradients it is rotated
    anew so that the filter's gradient flows."""
    sk = tp.Skeleton(["a", "b", "c"], [-1, 0, 0], [(7, 3), (7, 3), (9, 5)])
    crf = tp.TreeCRF(sk, in_channels=2, num_orientations=4, stride=2, unary_method="direct").double()
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for f in crf.filter_bank.filters:
            f.copy_(torch.randn(f.shape, generator=g, dtype=torch.float64))
    feats = torch.randn(1, 2, 17, 13, generator=g, dtype=torch.float64)

    def fresh() -> torch.Tensor:
        filters = list(crf.filter_bank.filters)
        return tp.oriented_filter_responses(feats.to(filters[0].dtype), filters, 4, stride=2, method="direct")

    with torch.no_grad():
        torch.testing.assert_close(crf.unaries(feats), fresh(), rtol=1e-12, atol=1e-12)
        assert all(("bank", i) in crf.filter_bank.cache for i in range(3)), "banks were not kept under no_grad"
        crf.filter_bank.filters[1][1, 3, 1] += 2.0  # part 1 shares a conv2d with part 0
        torch.testing.assert_close(crf.unaries(feats), fresh(), rtol=1e-12, atol=1e-12)
    crf.float()
    with torch.inference_mode():
        torch.testing.assert_close(crf.unaries(feats.float()), fresh(), rtol=1e-5, atol=1e-5)
    crf.double()
    crf.unaries(feats).sum().backward()
    assert all(f.grad is not None and bool(f.grad.abs().sum() > 0) for f in crf.filter_bank.filters)


@pytest.mark.parametrize("scale", [1.0, 80.0])
def test_deferred_checks_agree_with_immediate_ones_and_rerun_inaccurate_passes(scale, monkeypatch):
    """On a GPU the sum-product passes read their accuracy flags once per pass (forced here on the
    CPU): ordinary float32 inputs need nothing more; inputs spanning hundreds of nats make some
    fused message inaccurate, and the pass must then be run again exactly."""
    crf = make_crf("branch", 4, num_bins=3, bin_size=2, mu_scale=1.0, seed=3, dtype=torch.float32)
    g = torch.Generator().manual_seed(4)
    phi = torch.randn(2, 4, 4, 11, 9, generator=g) * scale
    phi[1, :, :, 8:] = -math.inf  # a batch's padding
    crf.defer_checks = False
    want = crf.distribution(phi)
    want_log_z = crf.distribution(phi).log_partition
    reads = []
    real = DeferredChecks.inaccurate
    monkeypatch.setattr(DeferredChecks, "inaccurate", lambda self: reads.append(real(self)) or reads[-1])
    crf.defer_checks = True
    got = crf.distribution(phi)
    _ = got.marginals
    assert reads == [scale > 1.0]  # one read for the whole pass; a rerun where it was inaccurate
    torch.testing.assert_close(got.log_partition, want.log_partition, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(got.marginals, want.marginals, rtol=1e-4, atol=1e-5)
    # far below the maximum a fused float32 message underflows to -inf: the rerun keeps those states
    finite = torch.isfinite(want.log_marginals)
    assert torch.equal(torch.isfinite(got.log_marginals), finite)
    torch.testing.assert_close(got.log_marginals[finite], want.log_marginals[finite], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(crf.distribution(phi).log_partition, want_log_z, rtol=1e-5, atol=1e-4)
    assert crf.distribution(phi).sample(3, torch.Generator().manual_seed(0)).shape == (3, 2, 4, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU on this machine)")
def test_a_cuda_parse_pass_reads_nothing_back_inside_its_loop():
    crf = make_crf("branch", 4, num_bins=3, bin_size=2, dtype=torch.float32, device="cuda")
    feats = torch.randn(2, 2, 24, 20, device="cuda")
    with torch.no_grad():
        phi = crf.unaries(feats)
        _ = crf.distribution(phi).marginals  # stages and spectra built (they read their offsets once)
        _ = crf.distribution(phi).argmax
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            crf.unaries(feats, check_values=False)
            pairwise = crf.pairwise()
            deferred = DeferredChecks().semiring
            _, messages = upward(phi, pairwise, deferred)
            downward(phi, messages, pairwise, deferred)
            upward(phi, pairwise, MaxSemiring)
        finally:
            torch.cuda.set_sync_debug_mode(0)


def test_fft_lengths_are_the_smallest_even_5_smooth_ones():
    from torchparse.unary.filters import fast_length

    def smooth_even(m: int) -> bool:
        if m % 2:
            return False
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        return m == 1

    for n in range(1, 400):
        m = fast_length(n)
        assert m >= n and smooth_even(m) and not any(smooth_even(k) for k in range(n, m))


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
@pytest.mark.parametrize("num_t", [1, 5, 12])
def test_the_direct_method_s_support_boxes_give_the_whole_canvas_correlation(stride, num_t):
    """The direct method correlates each rotation cropped to the box its pixels fill; the plain
    reference correlates the whole canvas, anchored, at every state."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(stride * 10 + num_t)
    bank = tp.OrientedFilterBank([(7, 3), (4, 2), (6, 4), (1, 1)], 2, num_t, stride, method="direct").double()
    with torch.no_grad():
        for f in bank.filters:
            f.copy_(torch.randn(f.shape, generator=g, dtype=torch.float64))
    feats = torch.randn(2, 2, 23, 19, generator=g, dtype=torch.float64)
    whole = []
    for i, rot in enumerate(bank.rotators):
        (hc, wc), (ay, ax) = rot.canvas_size, rot.anchor
        padded = F.pad(feats, (ax, wc - 1 - ax, ay, hc - 1 - ay))
        whole.append(F.conv2d(padded, bank.bank(i), stride=stride))
    with torch.no_grad():
        torch.testing.assert_close(bank(feats), torch.stack(whole, 1), rtol=1e-12, atol=1e-12)


def test_auto_turns_to_the_fft_when_the_size_repeats_and_gives_the_same_numbers():
    """``auto`` correlates a mid-size filter directly at a new size and through the FFT (its
    spectra kept) when the next features have the same size; the values agree to rounding."""
    g = torch.Generator().manual_seed(7)
    bank = tp.OrientedFilterBank([(16, 8), (3, 1)], 2, 4).double()
    with torch.no_grad():
        for f in bank.filters:
            f.copy_(torch.randn(f.shape, generator=g, dtype=torch.float64))
    first, second = (torch.randn(1, 2, 40, 36, generator=g, dtype=torch.float64) for _ in range(2))
    with torch.no_grad():
        direct = bank(first)
        assert not any(key[0] == "spectrum" for key in bank.cache.slots())
        by_fft = bank(second)
        assert ("spectrum", 0) in bank.cache and ("spectrum", 1) not in bank.cache
        bank.method = "direct"
        torch.testing.assert_close(by_fft, bank(second), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(direct, bank(first), rtol=1e-10, atol=1e-10)
