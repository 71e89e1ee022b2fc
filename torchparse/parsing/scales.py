"""The person's scale as a latent variable: a pose model searched over a pyramid of image scales.

A model knows people of one size (those it was trained on, about 140 pixels tall for the shipped
ones). A photo of any size is resized by a factor ``f_s`` for each scale ``s`` of a pyramid so
that a person of the searched height ``h_s`` meets the model at its own size; each resized image
is parsed exactly, and the scale joins the pose as a latent variable of one distribution:

``P(L, s | I) = w_s exp(score_s(L)) / Z``, ``Z = sum_s w_s Z_s``, ``w_s = pi_s / N_s``,

with ``Z_s`` and ``score_s`` the tree CRF's own at scale ``s``, ``pi_s`` the prior over scales
(uniform over those searched) and ``N_s`` the number of root states at scale ``s``: a location
prior uniform over each scale's grid, so that a larger image does not win by having more
positions. Since every scale's CRF is exact, so is the mixture: ``log Z`` is the log-sum-exp of
``log Z_s + log w_s``, ``P(s | I) = w_s Z_s / Z``, the marginals are each scale's marginals times
``P(s | I)``, the MAP pose is the best ``(s, L)`` over all scales, samples draw the scale first,
and the entropy is ``H(s) + sum_s P(s | I) H(L | s)`` (the scales' pose sets are disjoint).

:class:`ScaleMixture` is that distribution over any per-scale distributions (for instance
:class:`~torchparse.PoseDistribution` objects, as the tests enumerate); :class:`ScaleSearch`
runs an :class:`~torchparse.IterativeParser` over a photo's pyramid, one scale at a time so that
memory stays that of the largest scale it parses, and returns a :class:`ScaleParse` in the
photo's own pixels. By default it is a cascade: the edge model alone scores every scale (its
log Z), and the region model re-parses only the few scales most probable under it; the scales
left out get weight 0, and the mixture is exact over those kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.distribution import part_confidence
from ..core.part_tree import PartTree
from .pose import PartGeometry, part_axes
from .result import ParseResult, shown_parse_maps

__all__ = ["ScaleMixture", "ScaleParse", "ScaleSearch", "figure_height"]


def figure_height(tree: PartTree, geometry: PartGeometry) -> float:
    """The model's own figure size in pixels, from its part geometry: for people, from the top of
    the head to the ankles of a standing figure.

    A part's reach is the farthest its subtree extends from its anchor, laid straight: its own
    length, or a child's distance (its mean offset) plus the child's reach. The figure is the
    root's reach plus the longest reach of the parts attached at the root's anchor itself (within
    a tenth of the root's length: they extend the figure the other way, as the head does from the
    neck; parts attached further along, as arms and legs, are inside the root's reach already).

    Examples:
        >>> import torchparse as tp
        >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
        >>> geometry = tp.PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
        >>> figure_height(tp.PartTree(["a", "b", "c"], specs, [0, 1, 2]), geometry)  # 6 + 4 along one chain
        10.0
        >>> round(figure_height(tp.PartTree.human10(), tp.pretrained("people").edge_model.geometry), 1)
        136.5
    """
    index = {name: i for i, name in enumerate(tree.names)}
    children: list[list[int]] = [[] for _ in tree.names]
    root = 0
    for i, part in enumerate(tree.parts):
        if part.parent is None:
            root = i
        else:
            children[index[part.parent]].append(i)

    def distance(i: int) -> float:
        return math.hypot(*geometry.mean_offsets[i])

    def reach(i: int) -> float:
        return max([geometry.lengths[i]] + [distance(c) + reach(c) for c in children[i]])

    at_anchor = [reach(c) for c in children[root] if distance(c) <= 0.1 * geometry.lengths[root]]
    return float(reach(root) + max(at_anchor, default=0.0))


class ScaleMixture:
    """``P(L, s | I)``: per-scale distributions joined with log weights ``log w_s`` (see the module).

    Args:
        members: ``S`` distributions over the same batch of ``B`` images, one per scale (each with
            ``log_partition`` ``(B,)``, and for what is asked of the mixture: ``argmax`` and
            ``max_score``, ``sample``, ``marginals``, ``entropy``, ``score``, as
            :class:`~torchparse.PoseDistribution` has); their grids may differ.
        log_weights: ``(S,)`` or ``(B, S)``: ``log w_s`` (prior and location normalisation).

    Every value is computed when first read and kept (the members do not change).

    Convention:
        Scales are indices ``0 .. S-1`` into ``members``; a pose is the ``(B, K, 3)`` states
        ``(t, y, x)`` on its scale's grid, always given with its scale ``(B,)``.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
        >>> small, large = crf(torch.randn(1, 1, 8, 8)), crf(torch.randn(1, 1, 12, 12))
        >>> mix = ScaleMixture([small, large], torch.tensor([-math.log(64.0), -math.log(144.0)]))
        >>> mix.scale_posterior.sum(-1).tolist(), mix.log_partition.shape
        ([1.0], torch.Size([1]))
        >>> scale, pose = mix.argmax
        >>> bool(torch.allclose(mix.log_prob(scale, pose), mix.max_score - mix.log_partition))
        True
    """

    def __init__(self, members: Sequence, log_weights: Tensor) -> None:
        if len(members) == 0:
            raise ValueError("a scale mixture needs at least one scale")
        log_weights = torch.as_tensor(log_weights)
        if log_weights.shape[-1] != len(members) or log_weights.dim() > 2:
            raise ValueError(
                f"log_weights must be (S,) or (B, S) with S = {len(members)}, got {tuple(log_weights.shape)}"
            )
        self.members = list(members)
        first = self.members[0].log_partition
        self.log_weights = log_weights.to(first.device, first.dtype).expand(first.shape[0], len(self.members))

    def _stacked(self, name: str) -> Tensor:
        return torch.stack([getattr(m, name) for m in self.members], -1)  # (B, S)

    @cached_property
    def log_partition(self) -> Tensor:
        """``(B,)`` log Z over every scale and pose."""
        return torch.logsumexp(self._stacked("log_partition") + self.log_weights, -1)

    @cached_property
    def scale_posterior(self) -> Tensor:
        """``(B, S)`` P(s | I), each row summing to 1."""
        return torch.softmax(self._stacked("log_partition") + self.log_weights, -1)

    @cached_property
    def max_score(self) -> Tensor:
        """``(B,)`` the largest ``log w_s + score_s(L)`` of any scale and pose."""
        return (self._stacked("max_score") + self.log_weights).amax(-1)

    @cached_property
    def argmax(self) -> tuple[Tensor, Tensor]:
        """``(scale (B,), pose (B, K, 3))``: the most likely scale and pose together."""
        best = (self._stacked("max_score") + self.log_weights).argmax(-1)
        poses = torch.stack([m.argmax for m in self.members])  # (S, B, K, 3)
        return best, poses[best, torch.arange(best.shape[0], device=best.device)]

    @cached_property
    def marginals(self) -> list[Tensor]:
        """``S`` tensors ``(B, K, T, H'_s, W'_s)``: P(l_i, s | I); for each part they sum to 1 over all scales."""
        weights = self.scale_posterior
        return [m.marginals * weights[:, s, None, None, None, None] for s, m in enumerate(self.members)]

    @cached_property
    def entropy(self) -> Tensor:
        """``(B,)`` the exact entropy ``H(s) + sum_s P(s | I) H(L | s)`` in nats."""
        p = self.scale_posterior
        scale_entropy = -(p * torch.where(p > 0, p.log(), torch.zeros_like(p))).sum(-1)
        conditional = torch.where(p > 0, p * self._stacked("entropy"), torch.zeros_like(p)).sum(-1)
        return scale_entropy + conditional

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """``n`` exact samples: ``(scales (n, B), poses (n, B, K, 3))``, the scale drawn first."""
        scales = torch.multinomial(self.scale_posterior, n, replacement=True, generator=generator).T  # (n, B)
        poses: Tensor | None = None
        for s in scales.unique().tolist():  # each scale drawn gives as many poses as it was drawn
            drawn = scales == s  # (n, B)
            own = self.members[s].sample(int(drawn.sum(0).max()), generator)  # (count, B, K, 3)
            rank = (drawn.cumsum(0) - 1).clamp(min=0).to(own.device)  # the j-th draw of s in a column: sample j
            picked = own.gather(0, rank[..., None, None].expand(n, *own.shape[1:]))
            # each draw belongs to one scale: a later scale overwrites the first one's picks where it is drawn
            poses = picked if poses is None else torch.where(drawn[..., None, None].to(own.device), picked, poses)
        return scales, poses

    def log_prob(self, scales: Tensor, poses: Tensor) -> Tensor:
        """``(B,)`` log P(L, s | I) of poses ``(B, K, 3)`` at scales ``(B,)``."""
        scores = torch.stack([m.score(poses) for m in self.members], -1)  # (B, S); a pose off a grid is not read
        picked = scores.gather(-1, scales.view(-1, 1)).squeeze(-1)
        return picked + self.log_weights.gather(-1, scales.view(-1, 1)).squeeze(-1) - self.log_partition


class _ScaleSummary:
    """What the mixture needs of one scale's final parse, kept after the parse itself is dropped
    (its maps are the memory of a whole scale): log Z, the MAP pose and score, the samples drawn."""

    def __init__(self, result: ParseResult, entropy: bool = False) -> None:
        distribution = result.distribution
        self.entropy = result.entropy.detach() if entropy else None
        self.log_partition = result.log_partition.detach()
        self.argmax = result.map_poses
        self.max_score = distribution.score(self.argmax).detach()
        self._samples = result.samples

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        if self._samples is None or self._samples.shape[0] < n:
            raise ValueError(
                f"this scale kept {0 if self._samples is None else self._samples.shape[0]} samples, not {n}"
            )
        return self._samples[:n]


class ScaleParse:
    """One photo parsed over a pyramid of scales (:class:`ScaleSearch`); everything in the photo's
    own pixels.

    Attributes:
        factors: ``(S,)`` the resize factor of each scale (resized size / photo size).
        person_heights: ``(S,)`` the person height in photo pixels each scale searches.
        mixture: the :class:`ScaleMixture` of the scales' final parses (batch of one image).
        scale_posterior: ``(S,)`` P(s | I) (0 at the scales the cascade did not re-parse).
        reparsed: ``(k,)`` the scales parsed by the whole pipeline (every scale without a cascade).
        edge_scale_posterior: ``(S,)`` float64 P(s | I) under the edge model alone, which chose
            the scales re-parsed (``None`` without a cascade).
        log_partition: log Z over every scale and pose (a 0-dim tensor).
        map_scale: the scale of the most likely ``(s, L)``.
        map_joints: ``(J, 2)`` float64 its keypoints ``(x, y)``.
        map_axes: ``(K, 2, 2)`` each part's anchor and far end ``(x, y)``.
        confidence: ``(K,)`` each part's posterior mass near its MAP state at the MAP scale
            (:func:`~torchparse.core.distribution.part_confidence`), times P(map_scale | I): the
            probability that the part lies there and at that scale.
        parse_maps: ``(K, h, w)`` P(part covers pixel | I) over every scale, at the photo's size
            (or its longest side capped by ``maps_side``).
        sample_scales, sample_joints, sample_axes: ``(n,)``, ``(n, J, 2)`` and ``(n, K, 2, 2)``:
            poses drawn from P(L, s | I) (``None`` unless asked for).
        entropy: the exact entropy of P(L, s | I) in nats (``None`` unless asked for).
        log_prob: log P(L_gt | I) of given ground-truth joints, ``logsumexp_s (log P(s | I) +
            log P(L_gt at scale s | I, s))``: the pose in photo pixels at any scale (``None``
            unless given; ``-inf`` where no scale supports it).
    """

    def __init__(self, **values) -> None:
        self.__dict__.update(values)

    @property
    def scale_posterior(self) -> Tensor:
        return self.mixture.scale_posterior[0]

    @property
    def log_partition(self) -> Tensor:
        return self.mixture.log_partition[0]

    def __repr__(self) -> str:
        return (
            f"ScaleParse(scales={len(self.factors)}, map_scale={self.map_scale}, "
            f"person_height={self.person_heights[self.map_scale]:.0f} px)"
        )


class ScaleSearch(nn.Module):
    """An :class:`~torchparse.IterativeParser` searched over a pyramid of image scales, the
    person's scale a latent variable (see the module).

    Args:
        parser: the pipeline, an :class:`~torchparse.IterativeParser` trained on people of about
            ``reference_height`` pixels.
        heights: ``(low, high)``: the person heights searched, as fractions of the photo's height.
        scales_per_octave: scales per halving of the person height (their spacing).
        max_upsampling: the largest resize factor (people smaller than ``reference_height /
            max_upsampling`` pixels are not searched: the model's grid cannot resolve them).
        reference_height: the model's person height in pixels (default: :func:`figure_height`).
        maps_side: the longest side of the parse maps returned (the photo's own size if smaller).
        confidence_window: ``(radius, orientation_radius)`` of the parts' confidence, in grid cells
            and orientation steps of the scale's grid (see
            :func:`~torchparse.core.distribution.part_confidence`).
        scale_bias: ``beta`` of a prior ``f_s ** beta`` over the resize factors, a calibration: a
            model's scores grow with the enlargement of an image beyond what its extra positions
            explain, so that without it the search prefers people smaller than they are
            (``beta < 0`` corrects that; 0: none). The default, -6, was chosen on PARSE and LSP
            validation images set into canvases 1, 2 and 3 times their size (people filling a
            third of the photo to all of it); see the README.
        reparse_scales: a cascade: the region model re-parses only the ``k`` scales most probable
            under the edge model alone (its log Z at every scale, from its upward pass, with the
            same weights ``w_s``); the other scales get weight 0, so that the mixture is exact
            over the scales kept. ``None``: the whole pipeline at every scale. The default, 1,
            was chosen on the validation canvases of ``scale_bias``: as accurate as the whole
            pipeline at every scale there (see the README), and the posterior over scales that
            chose it is :attr:`ScaleParse.edge_scale_posterior`.

    Convention:
        Photos are RGB uint8 ``(H, W, 3)``; keypoints ``(x, y)`` in the photo's pixels, 0-based,
        pixel centres at integers (a resize maps ``x`` to ``(x + 0.5) f - 0.5``).

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> search = tp.ScaleSearch(tp.pretrained("people"))
        >>> [round(h) for h in search.person_heights((600, 400))]  # a 600 x 400 photo: 60 .. 600 px people
        [600, 424, 300, 212, 150, 106, 75]
        >>> found = search(np.zeros((300, 200, 3), np.uint8), iterations=0)
        >>> found.map_joints.shape, round(float(found.scale_posterior.sum()), 4), found.parse_maps.shape
        ((14, 2), 1.0, torch.Size([10, 300, 200]))
    """

    def __init__(
        self,
        parser: nn.Module,
        heights: tuple[float, float] = (0.1, 1.0),
        scales_per_octave: int = 2,
        max_upsampling: float = 2.0,
        reference_height: float | None = None,
        maps_side: int = 1024,
        confidence_window: tuple[int, int | None] = (1, 1),
        scale_bias: float = -6.0,
        reparse_scales: int | None = 1,
    ) -> None:
        super().__init__()
        low, high = heights
        if not 0 < low <= high:
            raise ValueError(f"heights must be 0 < low <= high (fractions of the photo's height), got {heights}")
        if scales_per_octave < 1 or not max_upsampling > 0 or maps_side < 1:
            raise ValueError(
                "scales_per_octave must be >= 1, max_upsampling > 0 and maps_side >= 1, got "
                f"{scales_per_octave}, {max_upsampling}, {maps_side}"
            )
        if reparse_scales is not None and reparse_scales < 1:
            raise ValueError(f"reparse_scales must be >= 1 or None (every scale), got {reparse_scales}")
        self.parser = parser
        self.heights = (float(low), float(high))
        self.scales_per_octave = scales_per_octave
        self.max_upsampling = float(max_upsampling)
        edge = parser.edge_model
        self.reference_height = float(reference_height or figure_height(edge.tree, edge.geometry))
        self.maps_side = maps_side
        self.confidence_window = confidence_window
        self.scale_bias = float(scale_bias)
        self.reparse_scales = reparse_scales

    def person_heights(self, size: tuple[int, int], person_height: float | None = None) -> list[float]:
        """The person heights (photo pixels) searched in a photo of ``size`` ``(H, W)``, tallest
        first: ``person_height`` alone when it is known."""
        if person_height is not None:
            if not person_height > 0:
                raise ValueError(f"person_height must be positive (pixels), got {person_height}")
            return [float(person_height)]
        low = max(self.heights[0] * size[0], self.reference_height / self.max_upsampling)
        high = self.heights[1] * size[0]
        if high < low:
            raise ValueError(
                f"the photo is {size[0]} pixels tall: people up to {high:.0f} px are smaller than the "
                f"{low:.0f} px this model can parse (max_upsampling={self.max_upsampling})"
            )
        step = 2 ** (-1 / self.scales_per_octave)
        count = 1 + math.floor(math.log(low / high) / math.log(step) + 1e-9)
        return [high * step**k for k in range(count)]

    @torch.inference_mode()
    def forward(
        self,
        image: np.ndarray,
        person_height: float | None = None,
        iterations: int | None = None,
        num_samples: int = 0,
        generator: torch.Generator | None = None,
        joints: np.ndarray | None = None,
        labelled: np.ndarray | None = None,
        entropy: bool = False,
    ) -> ScaleParse:
        """Parse one photo ``(H, W, 3)`` over the pyramid (or at ``person_height`` pixels);
        ``joints`` ``(J, 2)`` (and ``labelled`` ``(J,)``): ground truth in photo pixels, for
        ``log_prob``; ``entropy``: also the exact entropy of P(L, s | I) (each scale's costs about
        three times its marginals)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"the photo must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
        size = image.shape[:2]
        heights = self.person_heights(size, person_height)
        iterations = self.parser.iterations if iterations is None else iterations
        first_pass, edge_posterior = self._scales_to_reparse(image, heights, iterations)
        reparsed = sorted(first_pass) if first_pass is not None else list(range(len(heights)))
        maps_scale = min(1.0, self.maps_side / max(size))
        maps_size = (max(1, round(size[0] * maps_scale)), max(1, round(size[1] * maps_scale)))
        scales, maps = [], _RunningMixture()  # the maps summed as they come: one scale's maps in memory
        for k, h in enumerate(heights):
            if k not in reparsed:
                edge = self.parser.edge_model
                scales.append(_dropped_scale(size, self.reference_height / h, len(edge.tree.parts), edge.device))
                continue
            scales.append(
                self._parse_scale(
                    image,
                    h,
                    len(heights),
                    maps_size,
                    iterations,
                    num_samples,
                    generator,
                    joints,
                    labelled,
                    entropy,
                    None if first_pass is None else first_pass.pop(k),
                )
            )
            maps.add(
                scales[-1]["log_weight"] + float(scales[-1]["summary"].log_partition[0]), scales[-1].pop("parse_maps")
            )
        mixture = ScaleMixture([s["summary"] for s in scales], torch.tensor([s["log_weight"] for s in scales]))
        posterior = mixture.scale_posterior[0]
        map_scale = int(mixture.argmax[0][0])
        best = scales[map_scale]
        sampled = _mixture_samples(mixture, scales, num_samples, generator) if num_samples else (None, None, None)
        return ScaleParse(
            factors=torch.tensor([s["factor"][0] for s in scales]),
            person_heights=torch.tensor(heights),
            mixture=mixture,
            reparsed=torch.tensor(reparsed),
            edge_scale_posterior=edge_posterior,
            map_scale=map_scale,
            map_joints=best["joints"],
            map_axes=best["axes"],
            confidence=best["confidence"] * float(posterior[map_scale]),
            parse_maps=maps.value(),
            sample_scales=sampled[0],
            sample_joints=sampled[1],
            sample_axes=sampled[2],
            log_prob=None if joints is None else _truth_log_prob([s["truth"] for s in scales], posterior),
            entropy=mixture.entropy[0] if entropy else None,
        )

    def _scales_to_reparse(self, image, heights, iterations) -> tuple[dict | None, Tensor | None]:
        """A cascade's first pass (``None, None`` without one): the edge model alone at every
        scale, its log Z from the upward pass, with the same weights; the ``reparse_scales`` most
        probable scales, each with its prepared inputs and edge responses for the whole pipeline
        (only those are kept: at most ``reparse_scales`` scales' responses in memory), and the
        edge model's posterior ``(S,)`` over the scales."""
        if iterations == 0 or self.reparse_scales is None or self.reparse_scales >= len(heights):
            return None, None
        edge = self.parser.edge_model
        log_posterior, kept = [], {}
        for k, h in enumerate(heights):
            resized, features, rgb, sizes = self._inputs(image, h)
            responses = self.parser.edge_responses(features)
            support = edge.with_support(responses, sizes, tuple(features.shape[-2:]))
            log_z = edge.crf.distribution(support).log_partition
            log_posterior.append(float(log_z[0]) + self._log_weight(len(heights), edge, image.shape[:2], sizes[0]))
            kept[k] = (resized, features, rgb, sizes, responses)
            if len(kept) > self.reparse_scales:
                del kept[min(kept, key=lambda j: log_posterior[j])]
        return kept, torch.softmax(torch.tensor(log_posterior, dtype=torch.float64), 0)

    def _inputs(self, image: np.ndarray, height: float) -> tuple[np.ndarray, Tensor, Tensor, list]:
        """The photo resized for people ``height`` pixels tall, and the parser's inputs of it on the
        models' device: ``(resized, edge features, RGB, sizes)``."""
        resized = _resized(image, self.reference_height / height)
        features, rgb, sizes = self.parser.prepare([resized])
        edge = self.parser.edge_model
        return resized, features.to(edge.device, edge.dtype), rgb.to(edge.device), sizes

    def _log_weight(self, count: int, model, size: tuple[int, int], resized: tuple[int, int]) -> float:
        """``log w_s``: the prior over the ``count`` scales, the location normalisation over the
        model's grid of the resized image and the scale bias (see the module)."""
        grid = model.grid_size(*resized)
        return (
            -math.log(count)
            - math.log(model.num_orientations * grid[0] * grid[1])
            + self.scale_bias * math.log(resized[0] / size[0])
        )

    def _parse_scale(
        self, image, height, count, maps_size, iterations, num_samples, generator, joints, labelled, entropy, first
    ) -> dict:
        """One scale's parse, reduced to what the mixture and the outputs need (in photo pixels):
        the parse itself, with its maps at the scale's resolution, is dropped on return.
        ``first``: the cascade's first pass at this scale (see :meth:`_scales_to_reparse`)."""
        size = image.shape[:2]
        resized, features, rgb, sizes, responses = (*self._inputs(image, height), None) if first is None else first
        scale = (resized.shape[0] / size[0], resized.shape[1] / size[1])
        truth = None if joints is None else _from_photo(joints, scale)[None]
        truth_labelled = None if labelled is None else np.asarray(labelled)[None]
        results = self.parser.parse_features(
            features, rgb, sizes, iterations, num_samples, truth, truth_labelled, generator, responses
        )
        final = results[-1]
        model = self.parser.region_model if len(results) > 1 else self.parser.edge_model
        samples = None if final.samples is None else final.samples[:, 0]
        return {
            "factor": scale,
            "summary": _ScaleSummary(final, entropy),
            "log_weight": self._log_weight(count, model, size, resized.shape[:2]),
            "joints": _to_photo(final.map_joints[0], scale),
            "axes": _to_photo(_axes(final.map_poses[0], model), scale),
            "confidence": part_confidence(final.marginals, final.map_poses, *self.confidence_window)[0].float().cpu(),
            # the final maps are only shown: painted on the coarse grid where there is one
            "parse_maps": _resized_maps(shown_parse_maps(self.parser, final, resized.shape[:2])[0], maps_size),
            "sample_joints": None if samples is None else _to_photo(model.decode(samples), scale),
            "sample_axes": None if samples is None else _to_photo(_axes(samples, model), scale),
            "truth": None if final.log_prob is None else float(final.log_prob[0]),
        }


def _resized_size(size: tuple[int, int], factor: float) -> tuple[int, int]:
    return max(1, round(size[0] * factor)), max(1, round(size[1] * factor))


def _resized(image: np.ndarray, factor: float) -> np.ndarray:
    height, width = _resized_size(image.shape[:2], factor)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)


class _DroppedScale:
    """A scale the cascade did not re-parse: in the mixture with weight 0 (``log w_s = -inf``)."""

    def __init__(self, parts: int, device: torch.device) -> None:
        self.log_partition = torch.full((1,), -math.inf, device=device)
        self.max_score = torch.full((1,), -math.inf, device=device)
        self.argmax = torch.zeros(1, parts, 3, dtype=torch.long, device=device)
        self.entropy = torch.zeros(1, device=device)

    def score(self, poses: Tensor) -> Tensor:
        return torch.full(poses.shape[:1], -math.inf, device=poses.device)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        raise ValueError("a scale that was not re-parsed has weight 0 and is never drawn")


def _dropped_scale(size: tuple[int, int], factor: float, parts: int, device: torch.device) -> dict:
    resized = _resized_size(size, factor)
    return {
        "factor": (resized[0] / size[0], resized[1] / size[1]),
        "summary": _DroppedScale(parts, device),
        "log_weight": -math.inf,
        "truth": -math.inf,
    }


def _resized_maps(maps: Tensor, size: tuple[int, int]) -> Tensor:
    return F.interpolate(maps[None].float(), size=size, mode="bilinear", align_corners=False)[0].cpu()


def _axes(pose: Tensor, model) -> np.ndarray:
    return part_axes(pose.cpu().numpy(), model.geometry.lengths, model.num_orientations, model.stride)


def _to_photo(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Points ``(..., 2)`` ``(x, y)`` of a resized image back in the photo's pixels."""
    points = np.asarray(points, dtype=np.float64)
    return (points + 0.5) / np.array([scale[1], scale[0]]) - 0.5


def _from_photo(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Points ``(..., 2)`` ``(x, y)`` of the photo in a resized image's pixels."""
    points = np.asarray(points, dtype=np.float64)
    return (points + 0.5) * np.array([scale[1], scale[0]]) - 0.5


def _truth_log_prob(per_scale: list[float], posterior: Tensor) -> float:
    log_posterior = torch.log(posterior.double().cpu())
    return float(torch.logsumexp(torch.tensor(per_scale, dtype=torch.float64) + log_posterior, 0))


def _mixture_samples(mixture: ScaleMixture, scales: list[dict], n: int, generator) -> tuple:
    """``n`` draws of ``(s, L)`` from the mixture: their scales ``(n,)``, keypoints ``(n, J, 2)``
    and part axes ``(n, K, 2, 2)`` in the photo's pixels."""
    drawn = mixture.sample(n, generator)[0][:, 0]
    picks = list(enumerate(drawn.tolist()))
    joints = np.stack([scales[s]["sample_joints"][j] for j, s in picks])
    return drawn, joints, np.stack([scales[s]["sample_axes"][j] for j, s in picks])


class _RunningMixture:
    """``sum_s P(s | I) maps_s`` accumulated one scale at a time, exactly: the running sum is kept
    relative to the largest log weight seen so far."""

    def __init__(self) -> None:
        self.top = -math.inf
        self.total: Tensor | None = None
        self.norm = 0.0

    def add(self, log_weight: float, maps: Tensor) -> None:
        if not math.isfinite(log_weight):
            if self.total is None:
                self.total = torch.zeros_like(maps)
            return
        if log_weight > self.top:
            shrink = math.exp(self.top - log_weight) if math.isfinite(self.top) else 0.0
            self.total = maps.clone() if self.total is None else self.total * shrink + maps
            self.norm = self.norm * shrink + 1.0
            self.top = log_weight
        else:
            weight = math.exp(log_weight - self.top)
            self.total = self.total + weight * maps
            self.norm += weight

    def value(self) -> Tensor:
        return self.total / self.norm if self.norm > 0 else self.total


def evaluate_scale_search(search: ScaleSearch, data, progress=None) -> dict:
    """MAP keypoints and ``log P(L_gt | I)`` of every example of ``data`` (prepared with its
    images) found by ``search``, in each image's own pixels.

    Returns:
        ``{"joints": (N, J, 2), "log_prob": (N,)}``, as :func:`~torchparse.learning.evaluate`.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.data.prepared import prepare
        >>> from torchparse.parsing.scales import evaluate_scale_search
        >>> data = prepare(list(SyntheticFigures(2, image_size=(150, 120))), tp.EdgeFeatures(), keep_images=True)
        >>> found = evaluate_scale_search(tp.ScaleSearch(tp.pretrained("parse"), heights=(0.8, 1.0)), data)
        >>> found["joints"].shape, found["log_prob"].shape
        ((2, 14, 2), (2,))
    """
    if data.images is None:
        raise ValueError("these prepared examples carry no images (prepare them with keep_images=True)")
    order = range(len(data))
    joints, log_probs = [], []
    for i in order if progress is None else progress(order, len(data), "parsing over scales"):
        found = search(data.images[i], joints=data.joints[i], labelled=data.labelled[i])
        joints.append(found.map_joints)
        log_probs.append(found.log_prob)
    return {"joints": np.stack(joints), "log_prob": np.array(log_probs)}
