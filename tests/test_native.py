"""The compiled max-plus operator (torchparse.core.native): building it, its checks, and its numbers
against the torch loop it replaces."""

from __future__ import annotations

import shutil

import pytest
import torch

from torchparse.core import fastpaths as sr
from torchparse.core import native
from torchparse.core.semiring import MaxSemiring, Stage

HAS_COMPILER = shutil.which("c++") is not None or shutil.which("g++") is not None


def test_the_operator_is_built_wherever_there_is_a_compiler(monkeypatch):
    if not HAS_COMPILER:
        pytest.skip("no C++ compiler on this machine: the torch loop serves (tested below)")
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)  # whatever the environment running the tests says
    native._loaded.cache_clear()
    try:
        assert native.available()
        assert hasattr(torch.ops.torchparse, "window_max")
    finally:
        native._loaded.cache_clear()


needs_kernel = pytest.mark.skipif(not native.available(), reason="the compiled max-plus kernel is not available")


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_compiled_stage_equals_the_torch_loop(dtype, dim, monkeypatch):
    g = torch.Generator().manual_seed(dim)
    x = torch.randn(2, 6, 37, 41, generator=g, dtype=dtype) * 5
    x[0, :, 30:] = float("-inf")
    x[1, 2] = float("-inf")
    length = 6 if dim == 1 else 45  # longer than a block of 32 outputs, and than the line
    kernel = torch.randn(length, generator=g, dtype=dtype)
    kernel[1] = float("-inf")
    stage = Stage(dim, kernel, torch.randint(-20, 6, (6,), generator=g)) if dim != 1 else Stage(1, kernel)
    with torch.no_grad():
        compiled = MaxSemiring.message(x, [stage])
        monkeypatch.setattr(sr, "_compiled_fits", lambda x, stage: False)
        loop = MaxSemiring.message(x, [stage])
    assert torch.equal(compiled, loop)


@needs_kernel
def test_nan_and_plus_infinity_are_left_to_the_torch_loop():
    """The kernel's plain comparison would drop a NaN that torch.maximum propagates."""
    x = torch.randn(1, 3, 8, 9)
    stage = Stage(3, torch.randn(4), 0)
    assert sr._compiled_fits(x, stage)
    for bad in (float("nan"), float("inf")):
        y = x.clone()
        y[0, 1, 2, 3] = bad
        assert not sr._compiled_fits(y, stage)
        with torch.no_grad():
            out = MaxSemiring.message(y, [stage])
        assert torch.isnan(out).any() if bad != bad else torch.isposinf(out).any()
    assert not sr._compiled_fits(x, Stage(3, torch.tensor([0.0, float("nan")]), 0))


@needs_kernel
def test_window_max_names_what_is_wrong():
    ext = torch.zeros(2, 1, 10, 3)
    with pytest.raises(RuntimeError, match="reach outside a line of 10"):
        native.window_max(ext, torch.zeros(4), 8, [0])
    with pytest.raises(RuntimeError, match="must be contiguous"):
        native.window_max(ext.transpose(2, 3), torch.zeros(2), 2, [0])
    with pytest.raises(RuntimeError, match="one offset per plane"):
        native.window_max(ext, torch.zeros(2), 2, [0, 1, 2])
    with pytest.raises(RuntimeError, match="float32 or float64"):
        native.window_max(ext.half(), torch.zeros(2), 2, [0])
    with pytest.raises(RuntimeError, match="non-empty 1-d"):
        native.window_max(ext, torch.zeros(0), 2, [0])


@needs_kernel
def test_window_max_equals_its_definition_across_threads():
    """Lines shared out over torch's threads give the numbers of a plain loop, whatever the count."""
    g = torch.Generator().manual_seed(3)
    ext = torch.randn(6, 5, 41, 7, generator=g, dtype=torch.float64)
    taps = torch.randn(9, generator=g, dtype=torch.float64)
    offsets = [0, 3]
    want = torch.full((6, 5, 30, 7), float("-inf"), dtype=torch.float64)
    for c in range(6):
        for q in range(9):
            start = offsets[c % 2] + q
            want[c] = torch.maximum(want[c], ext[c, :, start : start + 30] + taps[q])
    threads = torch.get_num_threads()
    try:
        for n in (1, 2, 4):
            torch.set_num_threads(n)
            assert torch.equal(native.window_max(ext, taps, 30, offsets), want)
    finally:
        torch.set_num_threads(threads)


def test_without_the_kernel_the_torch_loop_gives_the_pose(monkeypatch):
    """TORCHPARSE_NATIVE=0 (or no compiler): message passing runs as before."""
    monkeypatch.setenv("TORCHPARSE_NATIVE", "0")
    native._loaded.cache_clear()
    try:
        assert not native.available()
        x = torch.randn(1, 4, 9, 7)
        kernel, starts = torch.randn(5), [0, -1, -2, -3]
        assert not sr._compiled_fits(x, Stage(2, kernel, starts))
        with torch.no_grad():
            out = MaxSemiring.message(x, [Stage(2, kernel, starts)])
        want = torch.full_like(x, float("-inf"))
        for t, start in enumerate(starts):
            for p in range(9):
                for q in range(5):
                    if 0 <= p + start + q < 9:
                        want[0, t, p] = torch.maximum(want[0, t, p], x[0, t, p + start + q] + kernel[q])
        assert torch.equal(out, want)
    finally:
        native._loaded.cache_clear()


@needs_kernel
def test_under_no_grad_inputs_that_require_grad_take_the_kernel(monkeypatch):
    """What decides the differentiable loop is whether autograd records, not ``requires_grad``
    alone: a MAP of unaries that require a gradient (under no_grad) still runs the kernel."""
    calls = []
    window_max = native.window_max
    monkeypatch.setattr(native, "window_max", lambda *a: calls.append(1) or window_max(*a))
    x = torch.randn(1, 4, 9, 7, requires_grad=True)
    stages = [Stage(1, torch.randn(4)), Stage(2, torch.randn(3, requires_grad=True), [0, -1, -2, -1])]
    with torch.no_grad():
        fast = MaxSemiring.message(x, stages)
    assert len(calls) == 2 and not fast.requires_grad
    with torch.enable_grad():
        recorded = MaxSemiring.message(x, stages)
    assert len(calls) == 2 and recorded.requires_grad
    assert torch.equal(fast, recorded.detach())


def test_a_failed_build_falls_back_with_a_warning(monkeypatch, caplog):
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)
    monkeypatch.setattr(native, "_registered", lambda: False)

    def refuse(**kwargs):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr("torch.utils.cpp_extension.load", refuse)
    native._loaded.cache_clear()
    try:
        with caplog.at_level("WARNING", logger="torchparse.core.native"):
            assert not native.available()
        assert "could not be built (no compiler here)" in caplog.text
    finally:
        native._loaded.cache_clear()


def test_a_compiler_refusing_march_native_gets_the_portable_flags(monkeypatch):
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)
    calls = []

    def fussy(**kwargs):
        calls.append(kwargs["extra_cflags"])
        if "-march=native" in kwargs["extra_cflags"]:
            raise RuntimeError("unrecognized command-line option '-march=native'")

    monkeypatch.setattr("torch.utils.cpp_extension.load", fussy)
    monkeypatch.setattr(native, "_registered", lambda: len(calls) == 2)  # registered once built
    native._loaded.cache_clear()
    try:
        assert native.available()
        assert len(calls) == 2 and "-march=native" in calls[0] and "-march=native" not in calls[1]
    finally:
        native._loaded.cache_clear()
