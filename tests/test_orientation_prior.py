"""The learned orientation prior of PoseModel (a bias per part and absolute orientation)."""

from __future__ import annotations

import numpy as np
import torch

from torchparse.data import SyntheticFigures
from torchparse.learning.learn import TrainConfig, prepare, train
from torchparse.parsing.model import PoseModel, RegionModel, model_from_config
from torchparse.parsing.pose import PartTree, fit_geometry
from torchparse.unary.features import EdgeFeatures


def _model(prior: bool, T: int = 4, stride: int = 4, dtype=torch.float64) -> tuple[PoseModel, list, torch.Tensor]:
    tree = PartTree.human10()
    data = list(SyntheticFigures(3, seed=3, image_size=(40, 36), clutter=2))
    joints = np.stack([e.joints for e in data])
    model = PoseModel(tree, fit_geometry(tree, joints, None, T, stride), T, stride, orientation_prior=prior).to(dtype)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.3)
    feats = torch.stack([EdgeFeatures()(e.image) for e in data]).to(dtype)
    return model, data, feats


def test_the_prior_adds_a_bias_per_part_and_orientation_to_the_unaries():
    model, _, feats = _model(True)
    sizes = [(40, 30), (40, 36), (33, 36)]  # two images smaller than the padded map
    plain = PoseModel.from_config({**model.config(), "orientation_prior": False}).double()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if k != "orientation_prior"})
    with_prior, without = model.unaries(feats, sizes), plain.unaries(feats, sizes)
    inside = torch.isfinite(without)
    assert torch.equal(inside, torch.isfinite(with_prior))
    bias = model.orientation_prior[None, :, :, None, None].expand_as(without)
    torch.testing.assert_close(with_prior[inside], (without + bias)[inside])
    assert not torch.allclose(with_prior[inside], without[inside])


def test_prior_gradients_gradcheck():
    model, data, feats = _model(True, T=4, stride=4)
    sizes = [(40, 30), (40, 36), (33, 36)]
    poses, known = model.encode(np.stack([e.joints for e in data]), None, sizes)
    known[1, 3:] = False  # latent parts: the clamped log Z is differentiated too
    loss = model.nll(feats, poses, sizes, known=known).sum()
    loss.backward()
    assert model.orientation_prior.grad is not None and model.orientation_prior.grad.abs().sum() > 0

    def nll(prior):
        del model.orientation_prior  # a plain tensor in the parameter's place, for gradcheck to vary
        model.orientation_prior = prior
        return model.nll(feats, poses, sizes, known=known)

    prior = model.orientation_prior.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(nll, (prior,))


def test_the_region_model_starts_from_the_edge_models_prior_and_checkpoints_keep_it():
    edge, _, _ = _model(True)
    region = RegionModel(edge).double()
    torch.testing.assert_close(region.orientation_prior, edge.orientation_prior)
    rebuilt = model_from_config(region.config())
    rebuilt.load_state_dict(region.state_dict())
    torch.testing.assert_close(rebuilt.orientation_prior, region.orientation_prior.float())
    old = {k: v for k, v in edge.config().items() if k != "orientation_prior"}  # a checkpoint from before the prior
    assert PoseModel.from_config(old).orientation_prior is None


def test_a_learned_prior_prefers_the_upright_torso_of_upright_figures():
    """Synthetic figures stand upright: the torso (neck to hips) points down the image, theta 0."""
    tree = PartTree.human10()
    figures = {"image_size": (80, 64), "clutter": 6, "size": (0.75, 0.85)}
    data = prepare(list(SyntheticFigures(24, seed=1, **figures)), EdgeFeatures())
    T = 8
    model = PoseModel(tree, fit_geometry(tree, data.joints, None, T, 2), T, 2, orientation_prior=True)
    train(model, data, TrainConfig(epochs=2, lr=0.05))
    root = model.orientation_prior[0].detach()
    assert root[0] > root[T // 2] + 0.5, root
