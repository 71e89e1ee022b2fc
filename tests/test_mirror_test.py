"""Test-time mirroring: responses averaged with the mirror image's, left and right swapped."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import DEVICES

import torchparse as tp


def people_edge_model(dtype=torch.float32, device="cpu") -> tp.PoseModel:
    return tp.pretrained("people").edge_model.to(device=device, dtype=dtype)


def mirrored_back(model: tp.PoseModel, responses: torch.Tensor) -> torch.Tensor:
    """Responses of a flipped image read in the original's frame: grid flipped, parts swapped,
    orientation theta read off -theta."""
    partner = list(range(len(model.tree.names)))
    for a, b in model.tree.symmetric_pairs:
        partner[a], partner[b] = b, a
    turned = [(-t) % model.num_orientations for t in range(model.num_orientations)]
    return responses.flip(-1)[:, partner][:, :, turned]


@pytest.mark.parametrize("device", DEVICES)
def test_mirror_averaged_responses_are_mirror_equivariant(device):
    model = people_edge_model(torch.float64, device)
    width = 4 * 30 + 1  # the flip maps the state grid onto itself
    image = torch.rand(1, 3, 150, width, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).to(device)
    averaged = model.mirror_averaged_responses(image)
    of_the_mirror = model.mirror_averaged_responses(image.flip(-1))
    assert torch.allclose(mirrored_back(model, of_the_mirror), averaged, atol=1e-9)
    plain = model.responses(image)
    assert not torch.allclose(plain, mirrored_back(model, model.responses(image.flip(-1))), atol=1e-3)
    assert torch.allclose(averaged, 0.5 * (plain + mirrored_back(model, model.responses(image.flip(-1)))))


@pytest.mark.parametrize("width", [121, 122, 124])
def test_any_width_keeps_the_grid_and_the_responses_own_half(width):
    model = people_edge_model(torch.float64)
    image = torch.rand(1, 3, 140, width, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    averaged, plain = model.mirror_averaged_responses(image), model.responses(image)
    assert averaged.shape == plain.shape
    widened = torch.nn.functional.pad(image, (0, (1 - width) % 4, 0, 0), mode="replicate")
    mirrored = mirrored_back(model, model.responses(widened.flip(-1)))[..., : plain.shape[-1]]
    assert torch.allclose(averaged, 0.5 * (plain + mirrored))


def test_mirror_averaging_refuses_channels_a_flip_changes():
    sk_model = tp.pretrained("parse").edge_model
    with pytest.raises(ValueError, match="channels a flip leaves as they are"):
        sk_model.mirror_averaged_responses(torch.zeros(1, 4, 60, 50))


def test_the_parser_mirror_test_reaches_every_iteration_and_its_checkpoint():
    parser = tp.pretrained("people")
    image = np.random.default_rng(2).integers(0, 256, (150, 121, 3), dtype=np.uint8)
    features = parser.prepare([image])[0]
    parser.mirror_test = True
    expected = parser.edge_model.mirror_averaged_responses(features)  # (a repeated size may take the FFT: allclose)
    assert torch.allclose(parser.edge_responses(features), expected, atol=1e-4)
    on = parser([image])
    parser.mirror_test = False
    off = parser([image])
    assert all(not torch.allclose(a.log_partition, b.log_partition) for a, b in zip(on, off, strict=True))
    parser.mirror_test = True
    assert tp.IterativeParser.from_checkpoint(parser.checkpoint()).mirror_test


def test_people_detections_read_the_mirror_average_only_when_asked():
    parser = tp.pretrained("people")
    photo = np.random.default_rng(3).integers(0, 256, (160, 220, 3), dtype=np.uint8)
    parser.mirror_test = False
    plain = tp.ScaleSearch(parser)._detections(photo, 150.0, -np.inf, 8)[0]
    parser.mirror_test = True
    mirrored = tp.ScaleSearch(parser, mirror_first_pass=True)._detections(photo, 150.0, -np.inf, 8)[0]
    own = tp.ScaleSearch(parser)._detections(photo, 150.0, -np.inf, 8)[0]
    assert not np.allclose(np.sort(plain), np.sort(mirrored))  # the two passes differ on this photo
    np.testing.assert_allclose(own, plain, rtol=1e-5)  # and by default they are the photo's own responses
