"""ConvFeatures and models with a feature module: shapes, gradcheck in float64, gradients from the
CRF's likelihood into the module, checkpoints, augmentation, and a synthetic training run in
which the learned features beat the paper's edges."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import DEVICES
from torch.autograd import gradcheck

import torchparse as tp
from torchparse.data.augment import RandomSimilarity
from torchparse.learning import TrainConfig, evaluate, prepare, train
from torchparse.unary.conv import ConvFeatures


def _tiny_model(features=None, dtype=torch.float32) -> tp.PoseModel:
    specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
    geometry = tp.PartGeometry([8.0, 6.0], [3, 3], [(0.0, 0.0), (8.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
    tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
    return tp.PoseModel(tree, geometry, 4, stride=4, features=features).to(dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("stride", [1, 2, 4, 8])
def test_output_grid_is_the_ceiling_of_the_image_over_the_stride(device, dtype, stride):
    net = ConvFeatures(width=4, depth=2, out_channels=5, stride=stride).to(device, dtype)
    out = net(torch.rand(2, 3, 29, 18, device=device, dtype=dtype))
    assert out.shape == (2, 5, -(-29 // stride), -(-18 // stride)) and out.dtype == dtype
    assert out.device.type == device and bool(torch.isfinite(out).all())


def test_the_receptive_field_is_what_it_says():
    """A pixel of the output changes with an image pixel exactly when it lies inside the field."""
    torch.manual_seed(0)
    net = ConvFeatures(width=3, depth=2, out_channels=2, stride=2, dilations=(1, 2)).double()
    for block in net.blocks:  # non-zero second convolutions, so that every path is open
        torch.nn.init.normal_(block.second.weight)
    image = torch.rand(1, 3, 64, 64, dtype=torch.float64, requires_grad=True)
    net(image)[0, :, 16, 16].sum().backward()
    rows = (image.grad[0].abs().sum((0, 2)) > 0).nonzero().flatten()
    assert int(rows.max() - rows.min() + 1) == net.receptive_field


def test_gradcheck():
    torch.manual_seed(1)
    net = ConvFeatures(width=2, depth=2, out_channels=3, stride=2).double()
    for block in net.blocks:
        torch.nn.init.normal_(block.second.weight, std=0.3)
    image = torch.rand(1, 3, 7, 6, dtype=torch.float64, requires_grad=True)
    assert gradcheck(net, (image,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradcheck_of_log_z_through_the_feature_module():
    """d log Z / d image and d log Z / d (module weights), checked in float64 on a tiny model."""
    torch.manual_seed(2)
    model = _tiny_model(ConvFeatures(width=2, depth=1, out_channels=2, stride=2), torch.float64)
    with torch.no_grad():
        for f in model.crf.filter_bank.filters:
            f.normal_()
    image = torch.rand(1, 3, 12, 8, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: model.posterior(x, [(12, 8)]).log_partition, (image,), eps=1e-6, atol=1e-5)
    weight = model.features.head.weight

    def log_z(w):
        with torch.no_grad():
            weight.copy_(w)
        return model.posterior(image.detach(), [(12, 8)]).log_partition

    loss = model.posterior(image.detach(), [(12, 8)]).log_partition.sum()
    (grad,) = torch.autograd.grad(loss, weight)
    w0 = weight.detach().clone()
    numeric = torch.zeros_like(w0)
    for idx in np.ndindex(*w0.shape):
        step = torch.zeros_like(w0)
        step[idx] = 1e-6
        numeric[idx] = (log_z(w0 + step) - log_z(w0 - step)).sum() / 2e-6
    with torch.no_grad():
        weight.copy_(w0)
    torch.testing.assert_close(grad, numeric, atol=1e-5, rtol=1e-4)


def test_the_likelihood_trains_the_feature_module():
    torch.manual_seed(3)
    model = _tiny_model(ConvFeatures(width=4, depth=1, out_channels=4, stride=2))
    with torch.no_grad():
        for f in model.crf.filter_bank.filters:
            f.normal_()
    image = torch.rand(2, 3, 16, 12)
    poses = torch.tensor([[[0, 0, 1], [0, 2, 1]], [[0, 1, 1], [0, 3, 1]]])
    model.nll(image, poses, [(16, 12), (16, 12)]).sum().backward()
    grads = [p.grad for p in model.features.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_a_model_with_a_feature_module_round_trips_through_its_config():
    model = _tiny_model(ConvFeatures(width=4, depth=1, out_channels=4, stride=2))
    clone = tp.PoseModel.from_config(model.config())
    clone.load_state_dict(model.state_dict())
    image = torch.rand(1, 3, 16, 12)
    torch.testing.assert_close(
        clone.posterior(image, [(16, 12)]).log_partition, model.posterior(image, [(16, 12)]).log_partition
    )
    assert clone.config() == model.config() and clone.stride == 4 and clone.crf.stride == 2
    with pytest.raises(ValueError, match=r"stride \(8\) must divide the model's stride \(4\)"):
        _tiny_model(ConvFeatures(width=4, depth=1, stride=8))
    with pytest.raises(ValueError, match=r"reads RGB images \(B, 3, H, W\)"):
        model.posterior(torch.rand(1, 1, 16, 12), [(16, 12)])


def test_an_oriented_gradients_module_inside_the_model():
    model = _tiny_model(tp.OrientedGradients(bins=6, stride=2))
    assert model.crf.in_channels == 6
    assert tp.PoseModel.from_config(model.config()).config() == model.config()
    assert model.posterior(torch.rand(1, 3, 16, 12), [(16, 12)]).marginals.shape == (1, 2, 4, 4, 3)


def test_random_similarity_moves_keypoints_with_the_pixels():
    """A bright dot on a joint lands where the transformed joint is."""
    augment = RandomSimilarity(rotation=30, scale=1.3)
    image = torch.zeros(1, 41, 37)
    joints = np.array([[10.0, 12.0], [25.0, 30.0]])
    for x, y in joints.astype(int):
        image[0, y - 1 : y + 2, x - 1 : x + 2] = 1.0
    for seed in range(5):
        turned, moved = augment(image, joints, torch.Generator().manual_seed(seed))
        for x, y in moved:
            yy, xx = round(y), round(x)
            assert float(turned[0, yy, xx]) > 0.5
    nan = np.array([[np.nan, np.nan], [20.0, 20.0]])
    assert np.isnan(augment(image, nan, torch.Generator())[1][0]).all()
    with pytest.raises(ValueError, match="scale must be >= 1"):
        RandomSimilarity(scale=0.8)


def test_augmented_training_resumes_exactly(tmp_path):
    figures = list(tp.data.SyntheticFigures(6, image_size=(48, 40), seed=0))
    data = prepare(figures, tp.EdgeFeatures("rgb"))
    tree = tp.PartTree.human10()
    geometry = tp.fit_geometry(tree, data.joints, data.labelled, 4, 4, margin_bins=3)

    def fresh():
        torch.manual_seed(0)
        return tp.PoseModel(tree, geometry, 4, 4, features=ConvFeatures(width=4, depth=1, out_channels=4, stride=2))

    augment = RandomSimilarity(10, 1.1)
    straight = fresh()
    history = train(straight, data, TrainConfig(epochs=2, batch_size=3, lr=0.01), augment=augment)
    first = fresh()
    train(first, data, TrainConfig(epochs=1, batch_size=3, lr=0.01), tmp_path / "m.pt", augment=augment)
    resumed = fresh()
    checkpoint = torch.load(tmp_path / "m.pt", weights_only=True)
    resumed.load_state_dict(checkpoint["state_dict"])
    again = train(resumed, data, TrainConfig(epochs=2, batch_size=3, lr=0.01), resume=checkpoint, augment=augment)
    assert again == pytest.approx(history)
    for a, b in zip(straight.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_learned_features_beat_the_papers_edges_on_synthetic_figures():
    """Figures over clutter full of distracting edges, their parts in colours of their own: binary
    edges cannot tell limbs from clutter, a small CNN trained through the CRF's likelihood learns to.
    Both models have the same tree, geometry, orientations and training budget."""
    kwargs = {"image_size": (56, 48), "clutter": 10}
    train_figures = list(tp.data.SyntheticFigures(48, seed=0, **kwargs))
    test_figures = list(tp.data.SyntheticFigures(16, seed=1, **kwargs))
    tree = tp.PartTree.human10()
    log_prob, error = {}, {}
    for name, featurize, module in (
        ("edges", tp.EdgeFeatures(), None),
        ("conv", tp.EdgeFeatures("rgb"), ConvFeatures(width=8, depth=2, out_channels=8, stride=2)),
    ):
        torch.manual_seed(0)
        data, test = prepare(train_figures, featurize), prepare(test_figures, featurize)
        geometry = tp.fit_geometry(tree, np.concatenate([data.joints, test.joints]), None, 8, 4, margin_bins=1)
        model = tp.PoseModel(tree, geometry, 8, 4, in_channels=1, features=module)
        train(model, data, TrainConfig(epochs=8, batch_size=8, lr=0.01 if module else 0.02))
        result = evaluate(model, test)
        log_prob[name] = float(np.mean(result["log_prob"]))
        error[name] = float(np.mean(np.linalg.norm(result["joints"] - test.joints, axis=-1)))
    assert log_prob["conv"] > log_prob["edges"] + 3, log_prob  # measured: -29.1 against -36.3
    assert error["conv"] < 0.7 * error["edges"], error  # mean joint error, pixels: 8.5 against 18.3


def test_the_channels_last_layout_gives_the_layers_own_results():
    """On the CPU the module runs its convolutions channels-last (faster there); the values must
    be those of the layers on the default layout, and the output contiguous."""
    torch.manual_seed(3)
    net = ConvFeatures(width=4, depth=2, out_channels=5, stride=4).double()
    images = torch.rand(2, 3, 37, 29, dtype=torch.float64)
    reference = net.head(torch.relu(net.blocks(net.stem((images - 0.5) * 4))))
    out = net(images)
    assert out.is_contiguous() and not reference.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out, reference, rtol=1e-12, atol=1e-12)
