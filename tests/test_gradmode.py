"""Gradients change what is kept, what runs in place and how the backward pass works, never the
forward numbers: bit for bit the same under ``torch.no_grad``, ``torch.inference_mode`` and with
gradients recorded."""

from __future__ import annotations

import copy
import math
from functools import partial

import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.caching import Cache, clear_caches, tensor_version
from torchparse.core import fastpaths
from torchparse.core.reference import reference_message
from torchparse.core.semiring import LogSemiring, Stage
from torchparse.gradmode import records_graph, values_with_gradient_of

MODES = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}


def _crf(sizes, dtype, stride=2):
    """A three-part chain whose filters are random, of the given sizes."""
    sk = tp.Skeleton(["a", "b", "c"], [-1, 0, 1], sizes)
    crf = tp.TreeCRF(sk, in_channels=2, num_orientations=6, stride=stride, num_bins=3, bin_size=2).to(dtype)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():
        for p in crf.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * (0.3 if p.dim() == 3 else 1.0))
    return crf


def _values(crf, feats, mode):
    with MODES[mode]():
        phi = crf.unaries(feats.requires_grad_(mode == "grad") if mode == "grad" else feats)
        d = crf.distribution(phi)
        out = [phi, d.log_partition, d.marginals]
        if mode == "grad":
            assert all(t.requires_grad for t in out), "no graph was recorded"
        return [t.detach().clone() for t in out]


# At stride 1, boxes of 3 x 3 filters are below every threshold (conv2d), those of 27 x 21 ones
# above both (the FFT).
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("sizes,fft", [([(3, 3), (3, 2), (2, 3)], False), ([(27, 21), (25, 21), (27, 19)], True)])
def test_unaries_log_z_and_marginals_are_bitwise_the_same_in_every_grad_mode(dtype, sizes, fft):
    crf = _crf(sizes, dtype, stride=1)
    assert [crf.filter_bank.uses_fft(i) for i in range(3)] == [fft] * 3
    feats = torch.randn(2, 2, 37, 33, generator=torch.Generator().manual_seed(1), dtype=dtype)
    feats[:, :, :, 20:] -= 60.0  # maps whose far sums need the fused message's headroom in float32
    for calls in (1, 2):  # a first call at this size, and one that keeps the spectra
        found = {}
        for mode in MODES:
            model = copy.deepcopy(crf)  # the same model, with the same history
            for _ in range(calls):
                found[mode] = _values(model, feats.detach().clone(), mode)
        for mode in ("no_grad", "inference"):
            for name, a, b in zip(("unaries", "log Z", "marginals"), found[mode], found["grad"], strict=True):
                assert torch.equal(a, b), f"{name} differ between {mode} and grad ({calls} calls)"


@pytest.mark.parametrize("sizes", [[(3, 3), (3, 2), (2, 3)], [(27, 21), (25, 21), (27, 19)]])
def test_the_gradients_of_the_forward_values_are_those_of_the_plain_computation(sizes):
    """The directly correlated unaries are differentiated through the FFT and the fused messages
    unscaled: the gradients must be those of autograd through the plain operations."""
    crf = _crf(sizes, torch.float64)
    plain = copy.deepcopy(crf)
    plain.filter_bank.method = "fft"
    feats = torch.randn(1, 2, 21, 19, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    grads = []
    for model in (crf, plain):
        x = feats.clone().requires_grad_(True)
        params = list(model.parameters())
        log_z = model.distribution(model.unaries(x)).log_partition.sum()
        grads.append(torch.autograd.grad(log_z, [x, *params], allow_unused=True))
    for a, b in zip(*grads, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_a_fused_message_gives_the_same_values_and_a_checked_gradient_with_a_graph():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 4, 9, 8, generator=g, dtype=torch.float64)
    kernels = [torch.randn(4, generator=g, dtype=torch.float64), torch.randn(3, generator=g, dtype=torch.float64)]

    def message(x, a, b):
        return LogSemiring.message(x, [Stage(1, a), Stage(2, b, -1)])

    with torch.no_grad():
        without = message(x, *kernels)
    inputs = [t.clone().requires_grad_(True) for t in (x, *kernels)]
    assert torch.equal(message(*inputs).detach(), without)
    assert torch.autograd.gradcheck(message, inputs)
    assert torch.autograd.gradgradcheck(message, inputs)  # the entropy differentiates a gradient


def _served_by(monkeypatch):
    """The answers of the fused message's written backward pass (``None``: the graph was rerun)."""
    seen = []
    written = fastpaths._fused_gradient

    def spy(*args):
        found = written(*args)
        seen.append(found is not None)
        return found

    monkeypatch.setattr(fastpaths, "_fused_gradient", spy)
    return seen


def _three_stages(g, dtype, num_t=4):
    kernels = [torch.randn(num_t, generator=g, dtype=dtype), torch.randn(3, generator=g, dtype=dtype)]
    kernels.append(torch.randn(5, generator=g, dtype=dtype))

    def stages(a, b, c):  # every window meets the grid (no -inf output, which gradcheck cannot difference)
        return [Stage(1, a), Stage(2, b, [-1, 0, -2, -1][:num_t]), Stage(3, c, -2)]

    return kernels, stages


def test_the_written_backward_of_a_fused_message_passes_gradcheck_and_serves(monkeypatch):
    seen = _served_by(monkeypatch)
    g = torch.Generator().manual_seed(6)
    x = torch.randn(2, 4, 9, 8, generator=g, dtype=torch.float64)
    kernels, stages = _three_stages(g, torch.float64)

    def message(x, *kernels):
        return LogSemiring.message(x, stages(*kernels))

    inputs = [t.clone().requires_grad_(True) for t in (x, *kernels)]
    assert torch.autograd.gradcheck(message, inputs)
    assert seen and all(seen)
    some = [inputs[0].detach(), inputs[1], inputs[2].detach(), inputs[3]]  # not every input wants one
    assert torch.autograd.gradcheck(message, some)
    assert torch.autograd.gradgradcheck(message, inputs)  # with create_graph: the rerun graph


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_written_backward_of_a_fused_message_matches_the_reference_with_minus_inf(monkeypatch, dtype):
    """-inf in the map and in a kernel, windows off the grid (-inf outputs), a map part 60 nats
    below its maximum (the forward's headroom): the gradients are those of autograd through
    the reference, computed in float64."""
    seen = _served_by(monkeypatch)
    g = torch.Generator().manual_seed(7)
    x = torch.randn(2, 6, 30, 28, generator=g, dtype=torch.float64)
    x[:, :, :, 14:] -= 60.0
    x[0, :, 3:6, 2] = -math.inf
    x[1] = -math.inf  # a map with nothing supported
    kernels = [torch.randn(6, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)]
    kernels.append(torch.randn(7, generator=g, dtype=torch.float64))
    kernels[2][1] = -math.inf

    def stages(a, b, c):
        return [Stage(1, a), Stage(2, b, [-2, 0, 1, -4, 3, -2]), Stage(3, c, -3)]

    weights = torch.rand(2, 6, 30, 28, generator=g, dtype=torch.float64)
    found = []
    for run, message in ((dtype, LogSemiring.message), (torch.float64, partial(reference_message, LogSemiring))):
        inputs = [t.to(run).requires_grad_(True) for t in (x, *kernels)]
        out = message(inputs[0], stages(*inputs[1:]))
        found.append(torch.autograd.grad(out, inputs, weights.to(run).masked_fill(out.isinf(), 0.0)))
    assert seen == [True]
    tol = 1e-9 if dtype == torch.float64 else 1e-5
    for got, want in zip(*found, strict=True):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got.double(), want, rtol=tol, atol=tol * float(want.abs().amax()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_written_backward_serves_lines_longer_than_the_dense_matrices(monkeypatch, dtype):
    """Lines of more than ``_DENSE_LINE`` cells run as banded products in blocks: gradcheck in
    float64, and the reference's gradients in float32 too."""
    seen = _served_by(monkeypatch)
    g = torch.Generator().manual_seed(9)
    long = fastpaths._DENSE_LINE + 20
    kernels, stages = _three_stages(g, torch.float64, num_t=2)
    for shape in ((1, 2, long, 2), (1, 2, 2, long)):  # the long line along y (dim 2), then along x (dim 3)
        x = torch.randn(shape, generator=g, dtype=torch.float64)
        if dtype == torch.float64:
            inputs = [t.clone().requires_grad_(True) for t in (x, *kernels)]
            assert torch.autograd.gradcheck(lambda x, *k: LogSemiring.message(x, stages(*k)), inputs)
            continue
        found = []
        for run, message in ((dtype, LogSemiring.message), (torch.float64, partial(reference_message, LogSemiring))):
            inputs = [t.to(run).requires_grad_(True) for t in (x, *kernels)]
            found.append(torch.autograd.grad(message(inputs[0], stages(*inputs[1:])).sum(), inputs))
        for got, want in zip(*found, strict=True):
            torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().amax()))
    assert seen and all(seen)


def test_where_a_sum_is_too_small_unscaled_the_rerun_graph_gives_the_gradient(monkeypatch):
    """float32 sums 100 nats below the map's maximum: the forward's headroom holds them, the
    unscaled backward could not (its graph takes float64 there); the written backward declines
    and the gradients are still the reference's."""
    seen = _served_by(monkeypatch)
    g = torch.Generator().manual_seed(8)
    x = torch.randn(1, 4, 12, 28, generator=g, dtype=torch.float64)
    x[:, :, :, 14:] -= 100.0
    kernels, stages = _three_stages(g, torch.float64)
    found = []
    for run, message in (
        (torch.float32, LogSemiring.message),
        (torch.float64, partial(reference_message, LogSemiring)),
    ):
        inputs = [t.to(run).requires_grad_(True) for t in (x, *kernels)]
        found.append(torch.autograd.grad(message(inputs[0], stages(*inputs[1:])).sum(), inputs))
    assert seen == [False]
    for got, want in zip(*found, strict=True):
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().amax()))


def test_values_with_gradient_of_runs_the_values_without_a_graph_and_differentiates_the_other():
    x = torch.tensor([0.5, -1.0], dtype=torch.float64, requires_grad=True)
    seen = []

    def values(t):
        seen.append(torch.is_grad_enabled())
        return t * 3.0

    y = values_with_gradient_of(values, lambda t: t * 2.0, x)  # a deliberately other gradient
    (grad,) = torch.autograd.grad(y.sum(), x)
    assert seen == [False] and torch.equal(y.detach(), x.detach() * 3) and torch.equal(grad, torch.full((2,), 2.0))
    with torch.no_grad():
        assert not values_with_gradient_of(values, lambda t: t, x).requires_grad


def test_a_cache_follows_its_tensors_and_keeps_nothing_with_a_graph_or_across_inference_mode():
    cache, w = Cache(), torch.zeros(3)
    made = []

    def get():
        return cache.get("slot", lambda: made.append(1) or w * 2, [w], key="k")

    first = get()
    assert get() is first and len(made) == 1
    w.add_(1.0)  # in place: a new version
    assert get() is not first and len(made) == 2
    w.data = torch.ones(3)  # new storage, the same version
    assert torch.equal(get(), torch.full((3,), 2.0)) and len(made) == 3
    with torch.inference_mode():
        inside = get()
        assert inside.is_inference() and get() is inside
    assert not get().is_inference()  # never an inference tensor outside the mode
    p = torch.zeros(2, requires_grad=True)
    assert cache.get("graph", lambda: p + 1, [p]).requires_grad and "graph" not in cache
    with torch.no_grad():
        assert cache.get("graph", lambda: p + 1, [p]) is cache.get("graph", lambda: p + 1, [p])
    with torch.inference_mode():
        assert tensor_version(torch.zeros(1)) is None


def test_the_models_own_their_caches_and_clear_caches_empties_them():
    crf = _crf([(3, 3), (3, 2), (2, 3)], torch.float32)
    feats = torch.randn(1, 2, 17, 15, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        d = crf(feats)
        tp.parse_maps(d.marginals, crf, (17, 15))
    assert len(crf.cache) and len(crf.filter_bank.cache)
    clear_caches(crf)
    assert not len(crf.cache) and not len(crf.filter_bank.cache)
    with pytest.raises(ValueError, match="takes modules"):
        clear_caches("crf")


@pytest.mark.parametrize("name", ["people", "parse"])
def test_the_same_numbers_with_and_without_gradients(name):
    parser = tp.pretrained(name)
    image = np.random.default_rng(3).integers(0, 256, (170, 130, 3), dtype=np.uint8)
    features, _, sizes = parser.prepare([image])
    model = parser.edge_model
    values = {}
    with torch.no_grad():  # the first call at this size; the next ones keep the filter spectra
        model.unaries(features, sizes)
    for mode in ("grad", "no_grad", "inference"):
        context = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
        with context():
            phi = model.unaries(features.requires_grad_(mode == "grad"), sizes)
            d = model.crf.distribution(phi)
            values[mode] = [t.detach() for t in (phi, d.log_partition, d.marginals, d.argmax)]
    for mode in ("no_grad", "inference"):
        phi, log_z, marginals, argmax = values[mode]
        for got, want in zip((phi, log_z, marginals, argmax), values["grad"], strict=True):
            assert torch.equal(got, want)


def test_records_graph_is_the_one_test():
    w = torch.zeros(2, requires_grad=True)
    assert records_graph(w) and not records_graph(torch.zeros(2))
    with torch.no_grad():
        assert not records_graph(w)
    with torch.inference_mode():
        assert not records_graph(torch.zeros(2))


def test_the_pairwise_terms_keep_their_stages_in_their_cache_per_inference_mode():
    crf = _crf([(3, 3), (3, 2), (2, 3)], torch.float32)
    with torch.no_grad():
        pw = crf.pairwise()
    kept = pw.stages(1, "up")
    assert pw.stages(1, "up") is kept and ("stages", 1, "up") in pw.cache.slots()
    with torch.inference_mode():
        inside = pw.stages(1, "up")
        assert inside is not kept and inside[0].kernel.is_inference()
    assert pw.stages(1, "up")[0].kernel.is_inference() is False
