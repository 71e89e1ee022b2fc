"""Gradients change what is kept and what runs in place, not the numbers (to float32 rounding)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchparse as tp


@pytest.mark.parametrize("name", ["people", "parse"])
def test_the_same_numbers_with_and_without_gradients(name):
    parser = tp.pretrained(name)
    image = np.random.default_rng(3).integers(0, 256, (170, 130, 3), dtype=np.uint8)
    features, _, sizes = parser.prepare([image])
    model = parser.edge_model
    values = {}
    for mode in ("grad", "no_grad", "inference"):
        context = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
        with context():
            phi = model.unaries(features.requires_grad_(mode == "grad"), sizes)
            d = model.crf.distribution(phi)
            values[mode] = [t.detach() for t in (phi, d.log_partition, d.marginals, d.argmax)]
    for mode in ("no_grad", "inference"):
        phi, log_z, marginals, argmax = values[mode]
        assert torch.allclose(phi, values["grad"][0], rtol=1e-5, atol=1e-4)
        assert torch.allclose(log_z, values["grad"][1], rtol=1e-6)
        assert torch.allclose(marginals, values["grad"][2], atol=1e-5)
        assert torch.equal(argmax, values["grad"][3])


def test_records_graph_is_the_one_test():
    from torchparse.gradmode import records_graph

    w = torch.zeros(2, requires_grad=True)
    assert records_graph(w) and not records_graph(torch.zeros(2))
    with torch.no_grad():
        assert not records_graph(w)
    with torch.inference_mode():
        assert not records_graph(torch.zeros(2))
