"""PoseDistribution: laziness, entropy, pairwise terms given as (batched) tensors, and the parse results on it."""

from __future__ import annotations

import pickle

import pytest
import torch
from helpers import DEVICES, brute_force, make_crf
from torch.autograd import gradcheck

import torchparse as tp
from torchparse.core import passing
from torchparse.core.semiring import LogSemiring, MaxSemiring, Stage, reference_stage

F64 = torch.float64


def _setup(tree="branch", T=3, stride=1, seed=0, device="cpu"):
    crf = make_crf(tree, T, stride, num_bins=3, bin_size=1, seed=seed, mu_scale=0.7, device=device)
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(2, 2, 3 * stride, 3 * stride, generator=g, dtype=F64).to(device)
    return crf, feats


def _brute_entropy(crf, feats):
    _, scores = brute_force(crf, feats)
    log_p = scores - torch.logsumexp(scores, 0)
    finite = torch.isfinite(log_p)
    return -(log_p[finite].exp() * log_p[finite]).sum()


def _batched_pairwise(crf: tp.TreeCRF, batch: int, seed: int) -> tp.BinnedPairwise:
    """The model's pairwise geometry with a different random weight row per image."""
    pw = crf.pairwise()
    g = torch.Generator().manual_seed(seed)

    def rows(alphas):
        return [None if a is None else torch.randn(batch, a.shape[-1], generator=g, dtype=F64) for a in alphas]

    return pw.with_weights(rows(pw.alpha_y), rows(pw.alpha_x), rows(pw.alpha_theta))


def _row(pw: tp.BinnedPairwise, b: int) -> tp.BinnedPairwise:
    def pick(alphas):
        return [None if a is None else a[b] for a in alphas]

    return pw.with_weights(pick(pw.alpha_y), pick(pw.alpha_x), pick(pw.alpha_theta))


@pytest.mark.parametrize("mode", ["grad", "no_grad", "inference"])
@pytest.mark.parametrize("tree", ["chain", "branch"])
def test_entropy_matches_enumeration(tree, mode):
    crf, feats = _setup(tree, T=2, seed=1)
    context = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
    with context():
        entropy = crf(feats).entropy
    assert entropy.requires_grad == (mode == "grad")
    for b in range(2):
        torch.testing.assert_close(entropy[b], _brute_entropy(crf, feats[b : b + 1]), rtol=1e-9, atol=1e-9)


def test_entropy_of_a_certain_pose_is_zero_and_of_a_uniform_one_is_the_log_count():
    crf, feats = _setup("chain", T=2, seed=2)
    with torch.no_grad():
        for p in crf.parameters():
            p.zero_()
    d = crf(feats)
    _, scores = brute_force(crf, feats[:1])
    supported = int(torch.isfinite(scores).sum())
    torch.testing.assert_close(d.entropy[0], torch.log(torch.tensor(float(supported), dtype=F64)))
    phi = torch.full_like(d.unaries, float("-inf"))
    phi[:, :, 0, 1, 1] = 0.0  # one state per part
    certain = crf.distribution(phi)
    if bool(torch.isfinite(certain.log_partition).all()):
        torch.testing.assert_close(certain.entropy, torch.zeros(2, dtype=F64), rtol=0, atol=1e-12)
    else:
        assert bool(certain.entropy.isnan().all())  # nothing supported: no entropy


def test_entropy_gradient_by_gradcheck():
    crf, feats = _setup("chain", T=2, seed=3)
    feats = feats[:1].clone().requires_grad_(True)
    assert gradcheck(lambda f: crf(f).entropy, (feats,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_quantities_are_computed_once_and_only_what_is_asked(monkeypatch):
    crf, feats = _setup(seed=4)
    calls = {"upward": 0, "downward": 0}
    for name in calls:
        real = getattr(passing, name)
        monkeypatch.setattr(
            f"torchparse.core.distribution.{name}",
            lambda *a, _real=real, _name=name: calls.__setitem__(_name, calls[_name] + 1) or _real(*a),
        )
    d = crf(feats)
    assert calls == {"upward": 0, "downward": 0}  # nothing until asked
    _ = d.log_partition, d.log_partition
    assert calls == {"upward": 1, "downward": 0}  # log Z: the upward pass alone, once
    _ = d.marginals, d.log_marginals, d.marginals
    assert calls == {"upward": 2, "downward": 1}
    _ = d.argmax, d.argmax
    assert calls == {"upward": 3, "downward": 1}


def test_marginals_first_give_log_partition_without_another_pass():
    crf, feats = _setup(seed=5)
    d = crf(feats)
    _ = d.marginals
    assert "log_partition" in d.__dict__
    torch.testing.assert_close(d.log_partition, crf(feats).log_partition, rtol=0, atol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_batched_pairwise_weights_equal_one_distribution_per_image(device):
    """Image-dependent pairwise terms (as a network would give them): every quantity of image b
    is that of the model with row b's weights, which brute force checks too."""
    crf, feats = _setup(seed=6, device=device)
    pw = _batched_pairwise(crf, 2, seed=7)
    pw = pw.with_weights(
        *([None if a is None else a.to(device) for a in alphas] for alphas in (pw.alpha_y, pw.alpha_x, pw.alpha_theta))
    )
    phi = crf.unaries(feats)
    d = crf.distribution(phi, pw)
    samples = d.sample(3000, torch.Generator(device).manual_seed(0))
    for b in range(2):
        one = crf.distribution(phi[b : b + 1], _row(pw, b))
        torch.testing.assert_close(d.log_partition[b], one.log_partition[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(d.marginals[b], one.marginals[0], rtol=1e-10, atol=1e-12)
        assert torch.equal(d.argmax[b], one.argmax[0])
        torch.testing.assert_close(d.entropy[b], one.entropy[0], rtol=1e-10, atol=1e-10)
        # brute force with the row's weights loaded into the model
        model = make_crf("branch", 3, 1, num_bins=3, bin_size=1, seed=6, mu_scale=0.7, device=device)
        with torch.no_grad():
            for i in range(1, model.num_parts):
                model.parts[i].alpha_y.copy_(pw.alpha_y[i][b])
                model.parts[i].alpha_x.copy_(pw.alpha_x[i][b])
                model.parts[i].alpha_theta.copy_(pw.alpha_theta[i][b])
        _, scores = brute_force(model, feats[b : b + 1])
        torch.testing.assert_close(d.log_partition[b], torch.logsumexp(scores, 0), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(d.max_score[b], scores.max(), rtol=1e-10, atol=1e-10)
        part_1 = torch.zeros_like(d.marginals[b, 1]).index_put_(
            tuple(samples[:, b, 1].unbind(-1)), torch.ones(3000, dtype=F64, device=device), accumulate=True
        )
        assert 0.5 * (part_1 / 3000 - d.marginals[b, 1]).abs().sum() < 0.06


def test_gradients_reach_pairwise_weights_given_as_tensors():
    """gradcheck of log Z and the marginals with respect to batched pairwise weights."""
    crf, feats = _setup("chain", T=2, seed=8)
    phi = crf.unaries(feats).detach()
    pw = _batched_pairwise(crf, 2, seed=9)
    leaves = [a.clone().requires_grad_(True) for a in pw.weights()]
    weights = torch.randn_like(phi)

    def run(*values):
        it = iter(values)
        ay, ax, at = list(pw.alpha_y), list(pw.alpha_x), list(pw.alpha_theta)
        for i in pw.order[1:]:
            ay[i], ax[i], at[i] = next(it), next(it), next(it)
        d = tp.PoseDistribution(phi, pw.with_weights(ay, ax, at))
        return d.log_partition, (d.marginals * weights).sum((1, 2, 3, 4))

    assert gradcheck(run, tuple(leaves), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("semiring", [LogSemiring, MaxSemiring], ids=["log", "max"])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_fast_stages_agree_with_the_reference(semiring, dim):
    g = torch.Generator().manual_seed(dim)
    x = torch.randn(2, 4, 7, 6, generator=g, dtype=F64) * 3
    x[0, :, :2] = float("-inf")
    length = 4 if dim == 1 else 5
    kernel = torch.randn(length, generator=g, dtype=F64)
    stage = Stage(dim, kernel) if dim == 1 else Stage(dim, kernel, [-2, 0, 1, -1])
    torch.testing.assert_close(semiring.stage(x, stage), reference_stage(semiring, x, stage), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        semiring.message(x, [stage]), reference_stage(semiring, x, stage), rtol=1e-10, atol=1e-10
    )


def test_bad_pairwise_terms_are_named():
    crf, feats = _setup(seed=10)
    pw = crf.pairwise()
    with pytest.raises(ValueError, match="odd number of bins"):
        pw.with_weights([None, torch.zeros(4), *pw.alpha_y[2:]], pw.alpha_x, pw.alpha_theta)
    rows = [None] + [torch.zeros(3, a.shape[-1], dtype=F64) for a in pw.alpha_y[1:]]
    with pytest.raises(ValueError, match="3 rows for 2 images"):
        crf.distribution(crf.unaries(feats), pw.with_weights(rows, pw.alpha_x, pw.alpha_theta))
    with pytest.raises(TypeError, match="BinnedPairwise"):
        tp.PoseDistribution(crf.unaries(feats), "not pairwise")
    with pytest.raises(ValueError, match="exactly one root"):
        tp.BinnedPairwise([-1, -1], [None] * 2, [None] * 2, [None] * 2, [None] * 2, [None] * 2)
    with pytest.raises(ValueError, match="positive int"):
        crf(feats).sample(0)


def test_filter_bank_alone_and_its_functional_form_agree():
    sizes = [(5, 3), (4, 2), (7, 3)]
    g = torch.Generator().manual_seed(11)
    feats = torch.randn(2, 3, 19, 15, generator=g, dtype=F64)
    for method in ("direct", "fft"):
        bank = tp.OrientedFilterBank(sizes, 3, 6, stride=2, part_channels=[[0], [1, 2], [0, 1, 2]], method=method)
        bank = bank.double()
        with torch.no_grad():
            for f in bank.filters:
                f.copy_(torch.randn(f.shape, generator=g, dtype=F64))
        filters = [f.detach().clone().requires_grad_(True) for f in bank.filters]
        got = tp.oriented_filter_responses(feats, filters, 6, 2, [[0], [1, 2], [0, 1, 2]], method)
        torch.testing.assert_close(got, bank(feats), rtol=1e-10, atol=1e-10)
        assert got.shape == (2, 3, 6, 10, 8)
        got.sum().backward()
        assert all(f.grad is not None and bool(f.grad.abs().sum() > 0) for f in filters)
    with pytest.raises(ValueError, match="2 channels, its part reads 1"):
        tp.oriented_filter_responses(feats, [torch.zeros(2, 3, 3)], 4, part_channels=[[0]])
    with pytest.raises(ValueError, match="non-empty sequence"):
        tp.oriented_filter_responses(feats, [], 4)


def test_parse_results_are_built_on_the_distribution_and_pickle_their_values():
    from suite import human_parser

    parser = human_parser(12)
    image = (torch.rand(60, 40, 3) * 255).to(torch.uint8).numpy()
    results = parser([image], iterations=1)
    last = results[-1]
    assert isinstance(last.distribution, tp.PoseDistribution)
    assert torch.equal(last.map_poses, last.distribution.argmax)
    assert last.entropy.shape == (1,) and bool(torch.isfinite(last.entropy).all())
    again = pickle.loads(pickle.dumps(last))
    assert again.distribution is None
    torch.testing.assert_close(again.marginals, last.marginals)
    assert torch.equal(again.map_poses, last.map_poses)
    torch.testing.assert_close(again.parse_maps, last.parse_maps)


def test_in_place_marginals_equal_the_reference():
    """The fast path (no gradients: sums, exponential and division in place) against the plain definition."""
    from torchparse.core.distribution import marginals_of
    from torchparse.core.fastpaths import marginals

    crf, feats = _setup(seed=12)
    phi = crf.unaries(feats).detach()
    phi[1] = float("-inf")  # an image with nothing supported: zeros, not NaN
    pairwise = crf.pairwise()
    beliefs, messages = passing.upward(phi, pairwise, LogSemiring)
    outside = passing.downward(phi, messages, pairwise, LogSemiring)
    with torch.no_grad():
        fast, fast_log = marginals(beliefs, outside)
    want, want_log = marginals_of(beliefs, outside)
    assert torch.equal(fast, want) and torch.equal(fast_log.isfinite(), want_log.isfinite())
    torch.testing.assert_close(fast_log[want_log.isfinite()], want_log[want_log.isfinite()], rtol=0, atol=0)
    assert bool((fast[1] == 0).all())


def test_placed_and_stacked_unary_maps_agree():
    from torchparse.core.fastpaths import stacked

    g = torch.Generator().manual_seed(13)
    maps = [torch.randn(2, 3, 4, 5, generator=g) for _ in range(4)]
    order = [2, 0, 3, 1]
    want = torch.stack(maps, 1)
    assert torch.equal(stacked(4, ((i, maps[i]) for i in order), differentiable=False), want)
    assert torch.equal(stacked(4, ((i, maps[i]) for i in order), differentiable=True), want)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_pose_distributions_and_mixtures_are_torch_distributions_with_their_shapes(dtype):
    from torchparse.core.distribution import CallableTensor, StructuredDistribution
    from torchparse.core.mixture import MixtureDistribution

    crf = make_crf("branch", 3, 1, num_bins=3, bin_size=1, seed=8, mu_scale=0.7, dtype=dtype)
    g = torch.Generator().manual_seed(8)
    d = crf(torch.randn(2, 2, 3, 3, generator=g, dtype=dtype))
    other = crf(torch.randn(2, 2, 4, 3, generator=g, dtype=dtype))
    mix = tp.ScaleMixture([d, other], torch.tensor([0.0, -0.5]))
    for dist, event in ((d, (4, 3)), (mix, (4, 4))):
        assert isinstance(dist, torch.distributions.Distribution) and isinstance(dist, StructuredDistribution)
        assert dist.batch_shape == (2,) and dist.event_shape == event
        assert dist.argmax.shape == (2, *event) and torch.equal(dist.mode, dist.argmax)
        assert dist.sample().shape == (2, *event) and dist.sample(3).shape == (3, 2, *event)
        assert dist.sample(torch.Size([2, 3])).shape == (2, 3, 2, *event)
        drawn = dist.sample((5,), torch.Generator().manual_seed(0))
        assert dist.log_prob(drawn).shape == (5, 2) and bool(torch.isfinite(dist.log_prob(drawn)).all())
        torch.testing.assert_close(dist.log_prob(drawn[1]), dist.log_prob(drawn)[1], rtol=0, atol=0)
        assert isinstance(dist.entropy, CallableTensor) and dist.entropy.dtype == dtype
        assert type(dist.entropy()) is torch.Tensor and torch.equal(dist.entropy(), dist.entropy)
        assert type(dist.entropy[0]) is torch.Tensor and type(dist.entropy + 1) is torch.Tensor
        torch.testing.assert_close(dist.perplexity(), dist.entropy.exp())  # torch.distributions calls entropy()
        with pytest.raises(ValueError, match="positive"):
            dist.sample((2, 0))
    assert isinstance(mix, MixtureDistribution) and isinstance(mix.marginals, tuple)
    assert torch.equal(pickle.loads(pickle.dumps(d.entropy)), d.entropy)  # pickles as a plain tensor


def test_a_mixture_of_one_member_is_that_member_and_weights_of_zero_are_left_out():
    from torchparse.core.mixture import MixtureDistribution

    crf, feats = _setup(seed=9)
    d = crf(feats)
    one = MixtureDistribution([d], torch.zeros(1, dtype=F64))
    torch.testing.assert_close(one.log_partition, d.log_partition, rtol=0, atol=0)
    torch.testing.assert_close(one.marginals[0], d.marginals, rtol=0, atol=0)
    torch.testing.assert_close(one.entropy, d.entropy, rtol=1e-12, atol=1e-12)
    assert torch.equal(one.split(one.argmax)[1], d.argmax) and bool((one.split(one.argmax)[0] == 0).all())
    # a member of weight 0 (log w = -inf): never the MAP, never drawn, nothing of the entropy
    other = crf(feats.flip(-1))
    mix = MixtureDistribution([other, d], torch.tensor([-float("inf"), 0.0], dtype=F64))
    torch.testing.assert_close(mix.log_partition, d.log_partition, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(mix.entropy, d.entropy, rtol=1e-10, atol=1e-10)
    assert bool((mix.split(mix.sample(50))[0] == 1).all()) and bool((mix.split(mix.argmax)[0] == 1).all())
    with pytest.raises(ValueError, match=r"outside 0\.\.1"):
        mix.log_prob(mix.join(torch.tensor([2, 0]), d.argmax))
    with pytest.raises(ValueError, match=r"\(\.\.\., K, 4\)"):
        mix.log_prob(d.argmax)


def test_the_marginal_log_prob_and_the_running_mixture_are_the_posterior_weighted_sums():
    from torchparse.core.mixture import MixtureDistribution, RunningMixture

    crf, feats = _setup(seed=10)
    members = [crf(feats), crf(feats * 0.5), crf(feats.flip(-2))]
    mix = MixtureDistribution(members, torch.tensor([0.3, -1.0, 0.2], dtype=F64))
    posterior = mix.member_posterior
    # a pose's probability at each member, marginalised over members
    pose = members[0].argmax
    conditional = torch.stack([m.log_prob(pose) for m in members], -1)
    torch.testing.assert_close(
        mix.marginal_log_prob(conditional), (posterior * conditional.exp()).sum(-1).log(), rtol=1e-12, atol=1e-12
    )
    # maps summed one member at a time, each with its unnormalised log posterior (image 0's)
    running = RunningMixture()
    scores = (torch.stack([m.log_partition for m in members], -1) + mix.log_weights).detach()
    order = [1, 0, 2]  # the largest weight neither first nor last
    for s in order:
        running.add(float(scores[0, s]), members[s].marginals[0])
    expected = sum(posterior[0, s] * members[s].marginals[0] for s in range(3))
    torch.testing.assert_close(running.value(), expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(mix.posterior_of(scores - mix.log_weights, mix.log_weights), posterior, rtol=0, atol=0)


def test_a_parse_result_gives_joints_axes_confidence_and_samples_in_pixels():
    from torchparse.core.distribution import CONFIDENCE_WINDOW, part_confidence
    from torchparse.parsing.pose import part_axes
    from torchparse.testing import toy_parser

    parser = toy_parser()
    image = (torch.rand(24, 20, 3, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8).numpy()
    last = parser([image, image[:, ::-1].copy()], num_samples=4, generator=torch.Generator().manual_seed(0))[-1]
    model = last.model
    axes = part_axes(last.argmax.numpy(), model.geometry.lengths, model.num_orientations, model.stride)
    assert last.axes.shape == (2, 2, 2, 2) and (last.axes == axes).all() and last.map_axes is last.axes
    assert last.map_poses is last.argmax and last.map_joints is last.joints and last.joints.shape == (2, 3, 2)
    torch.testing.assert_close(last.confidence, part_confidence(last.marginals, last.argmax, *CONFIDENCE_WINDOW))
    torch.testing.assert_close(last.confidence, last.distribution.confidence(last.argmax))  # one default window
    assert last.sample_joints.shape == (4, 2, 3, 2) and last.sample_axes.shape == (4, 2, 2, 2, 2)
    for n in range(4):
        assert (last.sample_joints[n] == model.decode(last.samples[n])).all()
    again = pickle.loads(pickle.dumps(last))
    assert again.model is None and (again.axes == last.axes).all() and (again.sample_joints == last.sample_joints).all()
