"""OrientedGradients: shapes, gradients (gradcheck in float64), exact quarter-turn equivariance, use under the CRF."""

from __future__ import annotations

import pytest
import torch
from helpers import DEVICES
from torch.autograd import gradcheck

import torchparse as tp
from torchparse.unary.gradients import OrientedGradients


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_dtypes_and_devices(device, dtype):
    layer = OrientedGradients(bins=7, cell=3, stride=3)
    out = layer(torch.rand(2, 3, 17, 13, dtype=dtype, device=device))
    assert out.shape == (2, 7, 6, 5) and out.dtype == dtype and out.device.type == device
    assert bool(torch.isfinite(out).all()) and bool((out >= 0).all()) and bool((out <= 0.2).all())


@pytest.mark.parametrize("colour", ["max", "gray"])
@pytest.mark.parametrize("signed", [False, True])
def test_gradcheck(colour, signed):
    g = torch.Generator().manual_seed(int(signed))
    image = torch.rand(1, 3, 6, 5, generator=g, dtype=torch.float64, requires_grad=True)
    layer = OrientedGradients(bins=4, signed=signed, cell=3, block=2, clip=None, colour=colour)
    assert gradcheck(layer, (image,), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize(("signed", "shift"), [(False, 4), (True, 2)])
def test_a_quarter_turn_of_the_image_shifts_the_orientation_channels_exactly(signed, shift):
    """Turned a quarter counter-clockwise as displayed, every gradient turns by pi/2: a shift by a
    quarter of 2 pi (signed, 8 bins: 2 channels) or half of pi (unsigned, 8 bins: 4 channels)."""
    g = torch.Generator().manual_seed(3)
    image = torch.rand(1, 3, 11, 11, generator=g, dtype=torch.float64)
    layer = OrientedGradients(bins=8, signed=signed, cell=3, block=1)
    turned = layer(torch.rot90(image, 1, (2, 3)))
    want = torch.roll(torch.rot90(layer(image), 1, (2, 3)), shift, dims=1)
    torch.testing.assert_close(turned, want, rtol=1e-12, atol=1e-12)


def test_the_strongest_gradient_lands_in_its_orientation_channel():
    layer = OrientedGradients(bins=4, cell=1, clip=None)
    rows = torch.arange(8.0).view(8, 1).expand(1, 3, 8, 8) / 8  # brighter downwards: angle 0
    cols = torch.arange(8.0).view(1, 8).expand(1, 3, 8, 8) / 8  # brighter to the right: angle pi/2
    assert int(layer(rows)[0, :, 4, 4].argmax()) == 0
    assert int(layer(cols)[0, :, 4, 4].argmax()) == 2


def test_gradients_reach_the_image_through_the_crf():
    layer = OrientedGradients(bins=6, cell=3, stride=1)
    crf = tp.TreeCRF(tp.Skeleton(["a", "b"], [-1, 0], [(5, 3), (4, 3)]), in_channels=6, num_orientations=4, stride=2)
    with torch.no_grad():
        for f in crf.filter_bank.filters:
            f.normal_()
    image = torch.rand(1, 3, 16, 12, requires_grad=True)
    crf(layer(image)).log_partition.sum().backward()
    assert image.grad is not None and bool(image.grad.abs().sum() > 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(bins=1), "bins must be at least 2"),
        (dict(cell=0), "must be positive"),
        (dict(colour="hsv"), "colour must be"),
        (dict(clip=0.0), "clip must be positive"),
    ],
)
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OrientedGradients(**kwargs)


def test_bad_images_are_named():
    layer = OrientedGradients()
    with pytest.raises(ValueError, match=r"RGB batch \(B, 3, H, W\)"):
        layer(torch.rand(3, 8, 8))
    with pytest.raises(ValueError, match="must be float"):
        layer(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))


@pytest.mark.parametrize("method", ["direct", "fft"])
def test_a_quarter_turn_of_the_image_permutes_the_unaries_exactly(method):
    """With the filters' channels declared orientation bins (channel_span), turning a filter by
    theta_t also turns the orientations it holds: the unaries of an image turned a quarter
    counter-clockwise are the turned unaries at orientation t + T/4."""
    g = torch.Generator().manual_seed(5)
    image = torch.rand(1, 3, 13, 13, generator=g, dtype=torch.float64)
    features = OrientedGradients(bins=8, cell=3, block=1)  # unsigned: span pi, a quarter turn = 4 channels
    bank = tp.OrientedFilterBank([(5, 3), (4, 1)], 8, 4, method=method, channel_span=torch.pi).double()
    with torch.no_grad():
        for f in bank.filters:
            f.copy_(torch.randn(f.shape, generator=g, dtype=torch.float64))
    phi = bank(features(image))  # (1, K, T, H, W)
    turned = bank(features(torch.rot90(image, 1, (2, 3))))
    want = torch.roll(torch.rot90(phi, 1, (3, 4)), 1, dims=2)  # orientation t -> t + 1 = t + T/4
    torch.testing.assert_close(turned, want, rtol=1e-9, atol=1e-9)
    plain = tp.OrientedFilterBank([(5, 3), (4, 1)], 8, 4, method=method).double()
    plain.load_state_dict(bank.state_dict())
    assert not torch.allclose(
        plain(features(torch.rot90(image, 1, (2, 3)))), want, atol=1e-3
    )  # without: not equivariant


def test_changing_channel_span_rebuilds_the_kept_banks():
    g = torch.Generator().manual_seed(6)
    bank = tp.OrientedFilterBank([(5, 3)], 4, 4, method="fft").double()
    with torch.no_grad():
        bank.filters[0].copy_(torch.randn(bank.filters[0].shape, generator=g, dtype=torch.float64))
        x = torch.rand(1, 4, 11, 9, generator=g, dtype=torch.float64)
        before = bank(x)  # banks and spectra kept
        bank.channel_span = torch.pi
        after = bank(x)
    fresh = tp.OrientedFilterBank([(5, 3)], 4, 4, method="fft", channel_span=torch.pi).double()
    fresh.load_state_dict(bank.state_dict())
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, fresh(x).detach(), rtol=1e-12, atol=1e-12)
