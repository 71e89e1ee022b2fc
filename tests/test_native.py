"""The compiled kernels (torchparse.native): building them, and the max-plus kernel against the torch
loop it replaces (the parse maps' orientation sum is tested with the parse maps, in test_region)."""

from __future__ import annotations

import shutil

import pytest
import torch

from torchparse import native
from torchparse import semiring as sr
from torchparse.semiring import MaxSemiring, Stage

HAS_COMPILER = shutil.which("cc") is not None or shutil.which("gcc") is not None


def test_the_kernel_is_built_wherever_there_is_a_c_compiler(monkeypatch):
    if not HAS_COMPILER:
        pytest.skip("no C compiler on this machine: the torch loop serves (tested below)")
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)  # whatever the environment running the tests says
    native._library.cache_clear()
    try:
        assert native.available()
    finally:
        native._library.cache_clear()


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
    with pytest.raises(ValueError, match="reach outside a line of 10"):
        native.window_max(ext, torch.zeros(4), 8, [0])
    with pytest.raises(ValueError, match="contiguous 4-d"):
        native.window_max(ext.transpose(2, 3), torch.zeros(2), 2, [0])
    with pytest.raises(ValueError, match="one offset per plane"):
        native.window_max(ext, torch.zeros(2), 2, [0, 1, 2])


@needs_kernel
def test_paint_sum_names_what_is_wrong():
    block = native.PAINT_BLOCK
    spectrum = torch.zeros(1, 2, 4, 70, dtype=torch.complex64)
    masks, ramps, flip = torch.zeros(2, 2, 2, 4, 2, block), torch.zeros(2, 2, 4, 2, block), torch.arange(4).repeat(2, 1)
    assert native.paint_sum(spectrum, masks, ramps, flip).shape == (1, 2, 4, 70)
    with pytest.raises(ValueError, match="4-d complex"):
        native.paint_sum(spectrum.real, masks, ramps, flip)
    with pytest.raises(ValueError, match=r"masks must be contiguous torch.float32 \(2, 2, 2, 4, 2, 64\)"):
        native.paint_sum(spectrum, masks.double(), ramps, flip)
    with pytest.raises(ValueError, match="ramps must be"):
        native.paint_sum(spectrum, masks, ramps[:, :1], flip)
    with pytest.raises(ValueError, match="an even T"):
        native.paint_sum(spectrum[:, :, :3], masks, ramps, flip)
    with pytest.raises(ValueError, match="a permutation of the 4 phases"):
        native.paint_sum(spectrum, masks, ramps, flip + 4)


def test_without_the_kernel_the_torch_loop_gives_the_pose(monkeypatch):
    """TORCHPARSE_NATIVE=0 (or no compiler): message passing runs as before."""
    monkeypatch.setenv("TORCHPARSE_NATIVE", "0")
    native._library.cache_clear()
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
        native._library.cache_clear()


def test_a_failed_build_falls_back_with_a_warning(monkeypatch, tmp_path, caplog):
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)
    monkeypatch.setenv("TORCHPARSE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    native._library.cache_clear()
    try:
        with caplog.at_level("WARNING", logger="torchparse.native"):
            assert not native.available()
        assert "could not be built" in caplog.text
    finally:
        native._library.cache_clear()


@needs_kernel
def test_the_library_is_built_once_per_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHPARSE_CACHE", str(tmp_path))
    native._library.cache_clear()
    try:
        assert native.available()
        built = list(tmp_path.glob("native-*.so"))
        assert len(built) == 1
        stamp = built[0].stat().st_mtime_ns
        native._library.cache_clear()
        assert native.available()
        assert [p.stat().st_mtime_ns for p in tmp_path.glob("native-*.so")] == [stamp]
        assert not [p for p in tmp_path.iterdir() if p.is_dir()]  # no scratch folder left
    finally:
        native._library.cache_clear()


def test_a_compiler_refusing_march_native_gets_the_portable_flags(monkeypatch, tmp_path):
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler on this machine")
    fussy = tmp_path / "fussy-cc"
    fussy.write_text(f'#!/bin/sh\nfor a in "$@"; do [ "$a" = -march=native ] && exit 1; done\nexec {compiler} "$@"\n')
    fussy.chmod(0o755)
    monkeypatch.setenv("CC", str(fussy))
    monkeypatch.setenv("TORCHPARSE_CACHE", str(tmp_path / "cache"))
    native._library.cache_clear()
    try:
        assert native.available()
        x = torch.randn(1, 3, 8, 9)
        stage = Stage(3, torch.randn(4), [0, -1, -2])
        with torch.no_grad():
            compiled = MaxSemiring.message(x, [stage])
            monkeypatch.setattr(sr, "_compiled_fits", lambda x, stage: False)
            assert torch.equal(compiled, MaxSemiring.message(x, [stage]))
    finally:
        native._library.cache_clear()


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


@pytest.mark.parametrize("step", [1, 2, 3])
@pytest.mark.parametrize("centre2", [(6, 4), (0, 0), (5, 2)])
def test_reflected_phases_give_the_spectra_of_the_turned_signal(step, centre2):
    """Phase p of a signal turned by pi about centre2 / 2 is ramps[p] times the conjugate of
    phase source[p]'s spectrum (on a circular grid, as the parse maps' rectangles use it)."""
    size = (5, 6)
    g = torch.Generator().manual_seed(step)
    signal = torch.randn(step * size[0], step * size[1], generator=g, dtype=torch.float64)
    rows, cols = torch.arange(signal.shape[0]), torch.arange(signal.shape[1])
    turned = signal[(centre2[0] - rows) % signal.shape[0]][:, (centre2[1] - cols) % signal.shape[1]]

    def spectra(x):
        return torch.stack([torch.fft.rfft2(x[a::step, b::step]) for a in range(step) for b in range(step)])

    source, ramps = native.reflected_phases(step, size, centre2)
    assert sorted(source) == list(range(step * step))
    torch.testing.assert_close(spectra(turned), ramps * spectra(signal)[source].conj())
