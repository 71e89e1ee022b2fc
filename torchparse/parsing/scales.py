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
:class:`~torchparse.PoseDistribution` objects, as the tests enumerate), a
:class:`~torchparse.core.mixture.MixtureDistribution` whose members are the scales;
:class:`ScaleSearch` runs an :class:`~torchparse.IterativeParser` over a photo's pyramid, one
scale at a time so that memory stays that of the largest scale it parses, and returns a
:class:`ScaleParse` (a :class:`~torchparse.ParseResult` of the one photo) in the photo's own
pixels. By default it is a cascade: the edge model alone scores every scale (its
log Z), and the region model re-parses only the few scales most probable under it; the scales
left out get weight 0, and the mixture is exact over those kept.

:meth:`ScaleSearch.people` finds every person of a photo: the edge model's posterior at every
scale scores each placement of the root part (its root max-scores, the best whole figure with its
root there) and, with the scale's log weight ``log w_s`` (plus the photo's ``log(S H W)``, so
that the score depends neither on the photo's size nor on the number of scales searched), the
peaks of every scale are detections on one footing; greedy non-maximum suppression across the
scales (:func:`~torchparse.parsing.people.suppress`) keeps the people, and each is re-parsed by
the whole pipeline in its own region of the photo at its own scale (a :class:`PersonParse`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.distribution import CONFIDENCE_WINDOW, StructuredDistribution
from ..core.mixture import MixtureDistribution, RunningMixture
from ..core.part_tree import PartTree
from ..data.crowds import joint_boxes
from .people import CONTAINMENT, clashes, detect_people, suppress
from .pose import PartGeometry
from .result import ParseResult, shown_parse_maps

__all__ = ["PersonParse", "ScaleMixture", "ScaleParse", "ScaleSearch", "figure_height"]

logger = logging.getLogger(__name__)

# The defaults of ScaleSearch.people, chosen with bench/crowds.py (--predictor people) on
# validation canvases of 1 to 4 people made from PARSE 81..100 and LSP 901..1000 (see
# docs/usage.md): the least detection score kept (nats), the largest intersection over union of
# two people's boxes, and the region each person is re-parsed in (its box widened on every side
# by this fraction of its longer side).
PEOPLE_THRESHOLD = 80.0
PEOPLE_OVERLAP = 0.5
REGION_MARGIN = 0.25
# The box of a person (ScaleSearch.people): its joints' box widened on every side by this fraction
# of its longer side (the rule of torchparse.data.CrowdCanvases' true boxes).
BOX_MARGIN = 0.1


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
        136.0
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


class ScaleMixture(MixtureDistribution):
    """``P(L, s | I)``: per-scale distributions joined with log weights ``log w_s`` (see the
    module): a :class:`~torchparse.core.mixture.MixtureDistribution` whose members are the scales.

    Args:
        members: ``S`` :class:`~torchparse.core.distribution.StructuredDistribution` objects over
            the same batch of ``B`` images, one per scale (for instance
            :class:`~torchparse.PoseDistribution` objects); their grids may differ.
        log_weights: ``(S,)`` or ``(B, S)``: ``log w_s`` (prior and location normalisation).

    Every value is computed when first read and kept (the members do not change).

    Convention:
        Scales are indices ``0 .. S-1`` into ``members``. A pose of the mixture carries its
        scale: a long tensor ``(B, K, 4)`` of ``(s, t, y, x)`` per part, ``(t, y, x)`` the state
        on scale ``s``'s grid (:meth:`split` gives ``(scales (B,), poses (B, K, 3))``).

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
        >>> small, large = crf(torch.randn(1, 1, 8, 8)), crf(torch.randn(1, 1, 12, 12))
        >>> mix = ScaleMixture([small, large], torch.tensor([-math.log(64.0), -math.log(144.0)]))
        >>> mix.scale_posterior.sum(-1).tolist(), mix.log_partition.shape, mix.argmax.shape
        ([1.0], torch.Size([1]), torch.Size([1, 2, 4]))
        >>> scale, pose = mix.split(mix.argmax)
        >>> bool(torch.allclose(mix.log_prob(mix.argmax), mix.max_score - mix.log_partition))
        True
    """

    @property
    def scale_posterior(self) -> Tensor:
        """``(B, S)`` P(s | I): :attr:`member_posterior` under the scales' name."""
        return self.member_posterior

    @property
    def map_scale_and_pose(self) -> tuple[Tensor, Tensor]:
        """``(scale (B,), pose (B, K, 3))``: :meth:`split` of :attr:`argmax` (the pair that
        ``argmax`` was; an alias kept for one release)."""
        return self.split(self.argmax)

    def sample_scales_and_poses(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """``(scales (n, B), poses (n, B, K, 3))``: :meth:`split` of ``sample(n)`` (the pair that
        ``sample`` was; an alias kept for one release)."""
        return self.split(self.sample(n, generator))


class _ScaleSummary(StructuredDistribution):
    """What the mixture needs of one scale's final parse, kept after the parse itself is dropped
    (its maps are the memory of a whole scale): log Z, the MAP pose and score, the samples drawn,
    and the entropy when asked for."""

    def __init__(self, result: ParseResult, entropy: bool = False) -> None:
        distribution = result.distribution
        self._kept_entropy = result.entropy.detach() if entropy else None
        self._log_partition = result.log_partition.detach()
        self._argmax = result.argmax
        self._max_score = distribution.score(self._argmax).detach()
        self._samples = result.samples
        super().__init__(self._argmax.shape[:1], self._argmax.shape[1:])

    @property
    def log_partition(self) -> Tensor:
        return self._log_partition

    @property
    def argmax(self) -> Tensor:
        return self._argmax

    @property
    def max_score(self) -> Tensor:
        return self._max_score

    @property
    def marginals(self):
        raise NotImplementedError("a scale's marginals are dropped after its parse (the parse maps hold their mixture)")

    def _entropy(self) -> Tensor:
        if self._kept_entropy is None:
            raise ValueError("this scale kept no entropy (parse with entropy=True)")
        return self._kept_entropy

    def _sample(self, n: int, generator: torch.Generator | None) -> Tensor:
        if self._samples is None or self._samples.shape[0] < n:
            raise ValueError(
                f"this scale kept {0 if self._samples is None else self._samples.shape[0]} samples, not {n}"
            )
        return self._samples[:n]


class _DroppedScale(StructuredDistribution):
    """A scale the cascade did not re-parse: in the mixture with weight 0 (``log w_s = -inf``)."""

    def __init__(self, parts: int, device: torch.device) -> None:
        self._device = device
        super().__init__((1,), (parts, 3))

    @property
    def log_partition(self) -> Tensor:
        return torch.full((1,), -math.inf, device=self._device)

    @property
    def max_score(self) -> Tensor:
        return torch.full((1,), -math.inf, device=self._device)

    @property
    def argmax(self) -> Tensor:
        return torch.zeros(1, self.event_shape[0], 3, dtype=torch.long, device=self._device)

    def _entropy(self) -> Tensor:
        return torch.zeros(1, device=self._device)

    def score(self, value: Tensor) -> Tensor:
        return torch.full(value.shape[:1], -math.inf, device=value.device)

    def _sample(self, n: int, generator: torch.Generator | None) -> Tensor:
        raise ValueError("a scale that was not re-parsed has weight 0 and is never drawn")


class ScaleParse(ParseResult):
    """One photo parsed over a pyramid of scales (:class:`ScaleSearch`): a
    :class:`~torchparse.ParseResult` of a batch of one, everything in the photo's own pixels,
    with the scales' own values besides. Its distribution is the :class:`ScaleMixture` of the
    scales' final parses, whose poses carry their scale (``(s, t, y, x)`` per part).

    Attributes:
        iteration: the number of region re-parses at each scale.
        distribution: the :class:`ScaleMixture` (``mixture`` is the same).
        log_partition: ``(1,)`` log Z over every scale and pose.
        argmax: long ``(1, K, 4)`` the most likely ``(s, L)``, ``(s, t, y, x)`` per part.
        joints: ``(1, J, 2)`` float64 its keypoints ``(x, y)`` (alias ``map_joints``).
        axes: ``(1, K, 2, 2)`` each part's anchor and far end ``(x, y)`` (alias ``map_axes``).
        confidence: ``(1, K)`` each part's posterior mass near its MAP state at the MAP scale
            (:func:`~torchparse.core.distribution.part_confidence`), times P(map_scale | I): the
            probability that the part lies there and at that scale.
        parse_maps: ``(1, K, h, w)`` P(part covers pixel | I) over every scale, at the photo's
            size (or its longest side capped by ``maps_side``).
        samples: long ``(n, 1, K, 4)`` draws of ``(s, L)`` from P(L, s | I), ``sample_joints``
            ``(n, 1, J, 2)`` and ``sample_axes`` ``(n, 1, K, 2, 2)`` their keypoints and axes
            (``None`` unless asked for).
        entropy: ``(1,)`` the exact entropy of P(L, s | I) in nats (``None`` unless asked for).
        log_prob: ``(1,)`` float64 log P(L_gt | I) of given ground-truth joints,
            ``logsumexp_s (log P(s | I) + log P(L_gt at scale s | I, s))``: the pose in photo
            pixels at any scale (``None`` unless given; ``-inf`` where no scale supports it).
        factors: ``(S,)`` the resize factor of each scale of the pyramid (resized size / photo
            size).
        person_heights: ``(S,)`` the person height in photo pixels each scale searches.
        reparsed: ``(k,)`` the scales parsed by the whole pipeline (every scale without a cascade).
        scale_posterior: ``(1, S)`` P(s | I) (0 at the scales the cascade did not re-parse).
        edge_scale_posterior: ``(1, S)`` float64 P(s | I) under the edge model alone, which chose
            the scales re-parsed (``None`` without a cascade).
        map_scale: long ``(1,)`` the scale of the most likely ``(s, L)``.
        sample_scales: long ``(n, 1)`` the scales of :attr:`samples` (``None`` without).

    The marginals of the scales are not kept (each scale's parse is dropped once its values are
    read): :attr:`parse_maps` holds their mixture.

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> found = tp.ScaleSearch(tp.pretrained("parse"))(np.zeros((300, 200, 3), np.uint8), person_height=150.0)
        >>> isinstance(found, tp.ParseResult), found.joints.shape, found.axes.shape, found.confidence.shape
        (True, (1, 14, 2), (1, 10, 2, 2), torch.Size([1, 10]))
        >>> found.argmax.shape, found.map_scale.tolist(), found.scale_posterior.tolist()  # (s, t, y, x) per part
        (torch.Size([1, 10, 4]), [0], [[1.0]])
    """

    def __init__(
        self,
        *,
        mixture: ScaleMixture,
        iteration: int,
        joints: np.ndarray,
        axes: np.ndarray,
        confidence: Tensor,
        parse_maps: Tensor,
        factors: Tensor,
        person_heights: Tensor,
        reparsed: Tensor,
        edge_scale_posterior: Tensor | None,
        samples: Tensor | None = None,
        sample_joints: np.ndarray | None = None,
        sample_axes: np.ndarray | None = None,
        log_prob: Tensor | None = None,
        entropy: Tensor | None = None,
    ) -> None:
        super().__init__(iteration, mixture, None, None, samples=samples, log_prob=log_prob)
        self.factors = factors
        self.person_heights = person_heights
        self.reparsed = reparsed
        self.edge_scale_posterior = edge_scale_posterior
        self._values.update(
            joints=joints,
            axes=axes,
            confidence=confidence,
            parse_maps=parse_maps,
            sample_joints=sample_joints,
            sample_axes=sample_axes,
            entropy=entropy,
        )

    @property
    def mixture(self) -> ScaleMixture:
        """:attr:`distribution`, the :class:`ScaleMixture` of the scales."""
        return self.distribution

    @property
    def scale_posterior(self) -> Tensor:
        """``(1, S)`` P(s | I)."""
        return self._value("scale_posterior", lambda: self.mixture.scale_posterior)

    @property
    def map_scale(self) -> Tensor:
        """Long ``(1,)``: the scale of :attr:`argmax`."""
        return ScaleMixture.split(self.argmax)[0]

    @property
    def sample_scales(self) -> Tensor | None:
        """Long ``(n, 1)``: the scales of :attr:`samples` (``None`` without)."""
        return None if self.samples is None else ScaleMixture.split(self.samples)[0]

    def confidence_within(
        self, radius: int = CONFIDENCE_WINDOW[0], orientation_radius: int | None = CONFIDENCE_WINDOW[1]
    ) -> Tensor:
        raise NotImplementedError(
            "the scales' marginals are not kept: the confidence is in the search's window (ScaleSearch's "
            "confidence_window)"
        )

    def __getstate__(self) -> dict:
        """Every value (a pickled result carries no distribution)."""
        _ = self.log_partition, self.argmax, self.scale_posterior
        return {**self.__dict__, "distribution": None, "model": None, "_parse_maps": None}

    def __repr__(self) -> str:
        scale = int(self.map_scale[0])
        return (
            f"ScaleParse(scales={len(self.factors)}, map_scale={scale}, "
            f"person_height={float(self.person_heights[scale]):.0f} px)"
        )


@dataclass(frozen=True)
class PersonParse:
    """One person of a photo (:meth:`ScaleSearch.people`): the detection and the person's own
    parse.

    Attributes:
        score: the detection score (nats): the best figure's score with its root there, plus its
            scale's log weight and ``log(S H W)`` (see the module), comparable across scales and
            photos.
        box: ``(4,)`` float64 ``(x0, y0, x1, y1)``: the box of :attr:`joints` widened on every
            side by a tenth of its longer side, clipped to the photo.
        person_height: the person height in photo pixels of the scale it was parsed at.
        region: ``(4,)`` int64 ``(x0, y0, x1, y1)``: the pixels of the photo it was re-parsed
            in, ``[x0, x1) x [y0, y1)`` (the whole photo for a single person).
        parse: the person's :class:`ScaleParse` in the region's pixels (a batch of one).

    Convention:
        :attr:`joints`, :attr:`axes` and :attr:`box` are ``(x, y)`` pixels of the photo, 0-based.

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> from torchparse.testing import toy_parser
        >>> photo = np.zeros((40, 60, 3), np.uint8)
        >>> photo[10:21, 10:14] = photo[16:27, 40:44] = 255  # two bright bars: two toy figures
        >>> people = tp.ScaleSearch(toy_parser(filters=1.0)).people(photo, person_height=10.0, threshold=10.0)
        >>> len(people), people[0].joints.shape, people[0].axes.shape, people[0].confidence.shape
        (2, (3, 2), (2, 2, 2), (2,))
        >>> people[0].score >= people[1].score, people[0].box.shape, people[0].region.dtype
        (True, (4,), dtype('int64'))
    """

    score: float
    box: np.ndarray
    person_height: float
    region: np.ndarray
    parse: ScaleParse

    @property
    def joints(self) -> np.ndarray:
        """``(J, 2)`` float64: the keypoints ``(x, y)`` of the person's MAP pose in the photo."""
        return self.parse.joints[0] + self.region[:2]

    @property
    def axes(self) -> np.ndarray:
        """``(K, 2, 2)`` float64: each part's anchor and far end ``(x, y)`` in the photo."""
        return self.parse.axes[0] + self.region[:2]

    @property
    def confidence(self) -> np.ndarray:
        """``(K,)``: each part's confidence (:attr:`ScaleParse.confidence`)."""
        return self.parse.confidence[0].numpy()

    @property
    def entropy(self) -> float | None:
        """The exact entropy of the person's P(L, s | region) in nats (``None`` unless asked for)."""
        return None if self.parse.entropy is None else float(self.parse.entropy[0])

    @property
    def sample_axes(self) -> np.ndarray | None:
        """``(n, K, 2, 2)``: the part axes of the person's samples in the photo (``None`` without)."""
        return None if self.parse.sample_axes is None else self.parse.sample_axes[:, 0] + self.region[:2]


@dataclass(frozen=True)
class _ScaleRequest:
    """What each scale of one photo's search is asked for (the same at every scale)."""

    count: int  # scales in the pyramid
    maps_size: tuple[int, int]
    iterations: int
    num_samples: int
    generator: torch.Generator | None
    joints: np.ndarray | None  # (J, 2) ground truth in the photo's pixels
    labelled: np.ndarray | None  # (J,)
    entropy: bool


@dataclass
class _ScaleRecord:
    """One scale's parse reduced to what the mixture and the outputs need, in the photo's pixels
    (batch of one); a dropped scale has its factor, summary and weights alone."""

    factor: tuple[float, float]
    summary: StructuredDistribution  # a _ScaleSummary or a _DroppedScale
    log_weight: float
    truth: float | None  # log P(L_gt | I, s)
    joints: np.ndarray | None = None  # (1, J, 2)
    axes: np.ndarray | None = None  # (1, K, 2, 2)
    confidence: Tensor | None = None  # (1, K)
    parse_maps: Tensor | None = None  # (1, K, h, w), dropped once added to the running mixture
    sample_joints: np.ndarray | None = None  # (n, 1, J, 2)
    sample_axes: np.ndarray | None = None  # (n, 1, K, 2, 2)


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
            :func:`~torchparse.core.distribution.part_confidence`; default:
            :data:`~torchparse.core.distribution.CONFIDENCE_WINDOW`).
        scale_bias: ``beta`` of a prior ``f_s ** beta`` over the resize factors, a calibration: a
            model's scores grow with the enlargement of an image beyond what its extra positions
            explain, so that without it the search prefers people smaller than they are
            (``beta < 0`` corrects that; 0: none). The default, -2, was chosen on PARSE and LSP
            validation images set into canvases 1, 2 and 3 times their size (people filling a
            third of the photo to all of it; ``bench/scale_canvases.py --sweep``, see
            docs/usage.md).
        reparse_scales: a cascade: the whole pipeline parses only the ``k`` scales most probable
            under a first pass (the edge model's log Z at every scale, from its upward pass, with
            the same weights ``w_s``); the other scales get weight 0, so that the mixture is
            exact over the scales kept. With no re-parse (``iterations=0``, the people model's)
            only the kept scales compute the rest of a parse (the MAP, the samples, the entropy
            and the maps). ``None``: the whole pipeline at every scale. The default, 1, was
            chosen on the validation canvases of ``scale_bias``, and the posterior over scales
            that chose it is :attr:`ScaleParse.edge_scale_posterior`.
        mirror_first_pass: whether the passes over the whole pyramid (the cascade's first pass,
            :meth:`people`'s detection pass) read the responses averaged with the mirror image's
            when the parser's ``mirror_test`` is on (twice the CNN's cost at every scale); the
            scales and people parsed whole read them either way. The default, off, was chosen on
            validation canvases: the cascade's choice of scale as accurate (strict PCP 57.4 %
            against 57.2 % with the mirror, at their best scale biases, on the canvases of
            ``scale_bias``), and the people found as well (``bench/crowds.py --limit 3``, 60
            people: recall 85.0 % either way, average precision 81.5 against 79.6 %, strict PCP of
            the people found 41.2 against 41.0 %, in 6.6 s a canvas against 20.5; one thread,
            beside other work).

        refine: whether the cascade's first pass also scores the two scales half a step of the
            pyramid either side of its best one (within the searched range), so that the person's
            height is searched at twice the pyramid's resolution for two more first-pass scales;
            they join the mixture as scales of their own. Without a cascade (or with a one-scale
            pyramid) nothing is refined. The default, on, was chosen on validation images (see
            docs/usage.md).

    Convention:
        Photos are RGB uint8 ``(H, W, 3)``; keypoints ``(x, y)`` in the photo's pixels, 0-based,
        pixel centres at integers (a resize maps ``x`` to ``(x + 0.5) f - 0.5``).

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> search = tp.ScaleSearch(tp.pretrained("people"))
        >>> [round(h) for h in search.person_heights((600, 400))]  # a 600 x 400 photo: 60 .. 600 px people
        [544, 385, 272, 192, 136, 96, 68]
        >>> found = search(np.zeros((300, 200, 3), np.uint8), iterations=0)  # a batch of one photo
        >>> found.joints.shape, round(float(found.scale_posterior.sum()), 4), found.parse_maps.shape
        ((1, 14, 2), 1.0, torch.Size([1, 10, 300, 200]))
        >>> found.scale_posterior.shape == (1, len(found.person_heights)), found.map_scale.shape
        (True, torch.Size([1]))
    """

    def __init__(
        self,
        parser: nn.Module,
        heights: tuple[float, float] = (0.1, 1.0),
        scales_per_octave: int = 2,
        max_upsampling: float = 2.0,
        reference_height: float | None = None,
        maps_side: int = 1024,
        confidence_window: tuple[int, int | None] = CONFIDENCE_WINDOW,
        scale_bias: float = -2.0,
        reparse_scales: int | None = 1,
        mirror_first_pass: bool = False,
        refine: bool = True,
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
        self.mirror_first_pass = bool(mirror_first_pass)
        self.refine = bool(refine)

    def person_heights(self, size: tuple[int, int], person_height: float | None = None) -> list[float]:
        """The person heights (photo pixels) of the pyramid of a photo of ``size`` ``(H, W)``,
        tallest first: the model's own height ``reference_height`` times every power of the
        spacing ``2 ** (-1 / scales_per_octave)`` within the searched range (the top of the range
        alone when none is), so that the pyramid holds the photo's own scale whenever a person
        of the model's own size is in range; ``person_height`` alone when it is known. The
        cascade's refinement (``refine``) adds scales between these."""
        if person_height is not None:
            if not person_height > 0:
                raise ValueError(f"person_height must be positive (pixels), got {person_height}")
            return [float(person_height)]
        low, high = self._height_range(size)
        octaves = self.scales_per_octave
        top = math.floor(octaves * math.log2(high / self.reference_height) + 1e-9)
        bottom = math.ceil(octaves * math.log2(low / self.reference_height) - 1e-9)
        heights = [self.reference_height * 2 ** (k / octaves) for k in range(top, bottom - 1, -1)]
        return heights or [high]

    def _height_range(self, size: tuple[int, int]) -> tuple[float, float]:
        """``(low, high)``: the person heights searched in a photo of ``size``, in its pixels."""
        low = max(self.heights[0] * size[0], self.reference_height / self.max_upsampling)
        high = self.heights[1] * size[0]
        if high < low:
            raise ValueError(
                f"the photo is {size[0]} pixels tall: people up to {high:.0f} px are smaller than the "
                f"{low:.0f} px this model can parse (max_upsampling={self.max_upsampling})"
            )
        return low, high

    def _refinements(self, height: float, size: tuple[int, int]) -> list[float]:
        """The heights half a step of the pyramid above and below ``height`` that lie in the
        searched range of a photo of ``size``."""
        low, high = self._height_range(size)
        half_step = 2 ** (1 / (2 * self.scales_per_octave))
        return [h for h in (height * half_step, height / half_step) if low <= h <= high]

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
        three times its marginals). A :class:`ScaleParse`, a batch of one."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"the photo must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
        size = image.shape[:2]
        heights = self.person_heights(size, person_height)
        iterations = self.parser.iterations if iterations is None else iterations
        first_pass, edge_posterior, heights = self._scales_to_reparse(image, heights, iterations)
        reparsed = sorted(first_pass) if first_pass is not None else list(range(len(heights)))
        maps_scale = min(1.0, self.maps_side / max(size))
        maps_size = (max(1, round(size[0] * maps_scale)), max(1, round(size[1] * maps_scale)))
        request = _ScaleRequest(len(heights), maps_size, iterations, num_samples, generator, joints, labelled, entropy)
        records: list[_ScaleRecord] = []
        maps = RunningMixture()  # the maps summed as they come: one scale's maps in memory
        for k, h in enumerate(heights):
            if k not in reparsed:
                edge = self.parser.edge_model
                records.append(_dropped_scale(size, self.reference_height / h, len(edge.tree.parts), edge.device))
                continue
            record = self._parse_scale(image, h, request, None if first_pass is None else first_pass.pop(k))
            maps.add(record.log_weight + float(record.summary.log_partition[0]), record.parse_maps)
            record.parse_maps = None
            records.append(record)
        mixture = ScaleMixture([r.summary for r in records], torch.tensor([r.log_weight for r in records]))
        posterior = mixture.scale_posterior[0]
        map_scale = int(mixture.split(mixture.argmax)[0][0])
        best = records[map_scale]
        samples, sample_joints, sample_axes = (
            _mixture_samples(mixture, records, num_samples, generator) if num_samples else (None, None, None)
        )
        truth = None
        if joints is not None:
            truth = mixture.marginal_log_prob(torch.tensor([[r.truth for r in records]], dtype=torch.float64))
        return ScaleParse(
            mixture=mixture,
            iteration=iterations,
            joints=best.joints,
            axes=best.axes,
            confidence=best.confidence * float(posterior[map_scale]),
            parse_maps=maps.value(),
            factors=torch.tensor([r.factor[0] for r in records]),
            person_heights=torch.tensor(heights),
            reparsed=torch.tensor(reparsed),
            edge_scale_posterior=edge_posterior,
            samples=samples,
            sample_joints=sample_joints,
            sample_axes=sample_axes,
            log_prob=truth,
            entropy=mixture.entropy() if entropy else None,
        )

    @torch.inference_mode()
    def people(
        self,
        image: np.ndarray,
        max_people: int | None = None,
        threshold: float = PEOPLE_THRESHOLD,
        overlap: float = PEOPLE_OVERLAP,
        containment: float = CONTAINMENT,
        person_height: float | None = None,
        iterations: int | None = None,
        num_samples: int = 0,
        generator: torch.Generator | None = None,
        entropy: bool = False,
        region_margin: float = REGION_MARGIN,
        candidates: int = 64,
    ) -> list[PersonParse]:
        """Every person of one photo ``(H, W, 3)``, each parsed in its own region at its own
        scale, best first.

        The detections are the peaks of the edge model's root max-scores at every scale of the
        pyramid (or at ``person_height`` alone), each scored on one footing (see the module and
        :attr:`PersonParse.score`); those scoring at least ``threshold`` are taken by decreasing
        score, and each whose box neither overlaps a better one by more than ``overlap``
        (intersection over union) nor lies inside one by more than ``containment``
        (intersection over the smaller box) is re-parsed by the whole pipeline in its region
        (its box widened by ``region_margin`` of its longer side) at its scale, ``iterations``
        region re-parses, ``num_samples`` samples, the entropy with ``entropy``. The re-parsed
        person is dropped when its own box breaks the same rules against a person kept before
        it (two detections that the re-parse found to be one person), until ``max_people`` are
        kept.

        ``max_people=1`` is the single-person search itself: one :class:`PersonParse` whose
        parse is :meth:`forward` of the whole photo (no threshold: the photo's best figure), its
        score that of the whole pipeline's MAP figure on the same footing.

        Args:
            image: the photo, RGB uint8 ``(H, W, 3)``.
            max_people: at most this many people (``None``: every one above ``threshold``).
            threshold: the least detection score (nats).
            overlap: the suppression's limit on two people's boxes' intersection over union, in ``[0, 1]``.
            containment: the suppression's limit on the intersection over the smaller box, in ``[0, 1]``.
            person_height: the people's height in photo pixels, when known (one scale).
            iterations: as :meth:`forward`, for each person.
            num_samples: as :meth:`forward`, for each person.
            generator: as :meth:`forward`.
            entropy: as :meth:`forward`, for each person.
            region_margin: the widening of a person's region, ``>= 0``.
            candidates: the root peaks considered at each scale, best first.

        Returns:
            The :class:`PersonParse` of each person, by decreasing score.

        Examples:
            >>> import numpy as np
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_parser
            >>> search = tp.ScaleSearch(toy_parser(filters=1.0))
            >>> photo = np.zeros((40, 60, 3), np.uint8)
            >>> photo[10:21, 10:14] = photo[16:27, 40:44] = 255  # two bright bars: two toy figures
            >>> everyone = search.people(photo, person_height=10.0, threshold=10.0)
            >>> [p.region.tolist() for p in everyone]  # each re-parsed in its own region
            [[3, 3, 18, 28], [33, 9, 48, 34]]
            >>> [len(search.people(photo, n, person_height=10.0, threshold=-50.0)) for n in (1, 2, 3)]
            [1, 2, 3]
            >>> one = search.people(photo, 1, person_height=10.0)[0]  # the single-person search
            >>> bool(np.array_equal(one.joints, search(photo, 10.0).joints[0])), one.region.tolist()
            (True, [0, 0, 60, 40])
        """
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"the photo must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
        if not region_margin >= 0:
            raise ValueError(f"region_margin must be >= 0, got {region_margin}")
        suppress(np.zeros((0, 4)), np.zeros(0), overlap, containment, max_people)  # checks the settings
        size = image.shape[:2]
        options = {"iterations": iterations, "num_samples": num_samples, "generator": generator, "entropy": entropy}
        if max_people == 1:
            found = self(image, person_height, **options)
            scale = int(found.map_scale[0])
            whole = (0, 0, size[1], size[0])
            return [self._person(found, self.figure_score(found, size), found.person_heights[scale], whole, size)]
        scores, boxes, heights = self._detections(image, person_height, threshold, candidates)
        kept: list[PersonParse] = []
        for i in suppress(boxes, scores, overlap, containment):
            region = _region(boxes[i], region_margin, size)
            crop = image[region[1] : region[3], region[0] : region[2]]
            try:
                parse = self(crop, float(heights[i]), **options)
            except ValueError as err:  # a region at the photo's edge smaller than the model's parts
                logger.info("a person at %s was not re-parsed: %s", boxes[i].round(1).tolist(), err)
                continue
            person = self._person(parse, float(scores[i]), float(heights[i]), region, size)
            if not clashes(person.box, [p.box for p in kept], overlap, containment):
                kept.append(person)
            if max_people is not None and len(kept) == max_people:
                break
        return kept

    @staticmethod
    def figure_score(found: ScaleParse, size: tuple[int, int]) -> float:
        """The score of ``found``'s MAP figure (a search of a photo of ``size`` ``(H, W)``) on the
        footing of :attr:`PersonParse.score`: its score plus its scale's log weight and
        ``log(S H W)`` (``S`` scales)."""
        return float(found.distribution.max_score[0]) + math.log(len(found.factors) * size[0] * size[1])

    def detection_score(self, score: float, model, size: tuple[int, int], resized: tuple[int, int]) -> float:
        """A figure's ``score`` under ``model`` on a photo of ``size`` ``(H, W)`` resized to
        ``resized``, on the footing of :attr:`PersonParse.score`: plus the scale's log weight
        ``log w_s`` and ``log(S H W)`` (``S`` scales searched), its prior and location
        normalisation per photo pixel."""
        return score + self._log_weight(1, model, size, resized) + math.log(size[0] * size[1])

    @staticmethod
    def _person(parse: ScaleParse, score: float, height: float, region, size: tuple[int, int]) -> PersonParse:
        region = np.asarray(region, dtype=np.int64)
        box = joint_boxes(parse.joints + region[:2], margin=BOX_MARGIN, size=size)[0]
        return PersonParse(score, box, float(height), region, parse)

    def _detections(
        self, image: np.ndarray, person_height: float | None, threshold: float, candidates: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The root peaks of the edge model at every scale, in the photo's pixels: their scores
        ``(D,)`` on the footing of :attr:`PersonParse.score`, boxes ``(D, 4)`` and person heights
        ``(D,)``, those scoring at least ``threshold``."""
        size = image.shape[:2]
        heights = self.person_heights(size, person_height)
        edge = self.parser.edge_model
        scores, boxes, people = [], [], []
        for h in heights:
            resized, features, _, sizes = self._inputs(image, h)
            responses, _ = self._first_pass_responses(features)
            support = edge.with_support(responses, sizes, tuple(features.shape[-2:]))
            # log w_s + log(S H W): the scale's prior and location normalisation per photo pixel
            offset = self.detection_score(0.0, edge, size, sizes[0])
            found = detect_people(
                edge.crf.distribution(support),
                edge,
                threshold=threshold - offset,
                overlap=1.0,
                containment=1.0,
                candidates=candidates,
            )[0]
            scale = (resized.shape[0] / size[0], resized.shape[1] / size[1])
            for d in found:
                scores.append(d.score + offset)
                boxes.append(_to_photo(d.box.reshape(2, 2), scale).reshape(4))
                people.append(h)
        return np.array(scores), np.array(boxes).reshape(-1, 4), np.array(people)

    def _scales_to_reparse(self, image, heights, iterations) -> tuple[dict | None, Tensor | None, list[float]]:
        """A cascade's first pass (``None, None, heights`` without one): the edge model alone at
        every scale, its log Z from the upward pass, with the same weights, and with ``refine``
        at the two scales half a step either side of the best; the ``reparse_scales`` most
        probable scales, each with its prepared inputs and edge responses for the whole pipeline
        (only those are kept: at most ``reparse_scales`` scales' responses in memory), keyed by
        their place among the heights scored; the edge model's posterior ``(1, S)`` over those;
        and the heights scored, tallest first."""
        refining = self.refine and len(heights) > 1
        if self.reparse_scales is None or (self.reparse_scales >= len(heights) and not refining):
            return None, None, heights
        edge = self.parser.edge_model
        size = image.shape[:2]
        scores, kept = {}, {}  # scores: height -> (log Z_s, log w_s)

        def log_mass(h: float) -> float:
            return sum(scores[h])

        def first_pass(h: float) -> None:
            resized, features, rgb, sizes = self._inputs(image, h)
            responses, the_parses = self._first_pass_responses(features)
            support = edge.with_support(responses, sizes, tuple(features.shape[-2:]))
            log_partition = float(edge.crf.distribution(support).log_partition[0])
            scores[h] = (log_partition, self._log_weight(1, edge, size, sizes[0]))
            kept[h] = (resized, features, rgb, sizes, responses, the_parses)
            if len(kept) > self.reparse_scales:
                del kept[min(kept, key=log_mass)]

        for h in heights:
            first_pass(h)
        if refining:
            for h in self._refinements(max(scores, key=log_mass), size):
                first_pass(h)
        heights = sorted(scores, reverse=True)
        posterior = MixtureDistribution.posterior_of(
            torch.tensor([[scores[h][0] for h in heights]], dtype=torch.float64),
            torch.tensor([[scores[h][1] for h in heights]], dtype=torch.float64),
        )
        # a plain first pass's responses are the own half of the kept scales' mirror average
        first = {
            heights.index(h): (*inputs, responses if parses else self.parser.edge_responses(inputs[1], own=responses))
            for h, (*inputs, responses, parses) in kept.items()
        }
        return first, posterior, heights

    def _first_pass_responses(self, features: Tensor) -> tuple[Tensor, bool]:
        """The edge responses a pass over the whole pyramid reads (see ``mirror_first_pass``), and
        whether they are those the parse itself reads."""
        if self.mirror_first_pass or not self.parser.mirror_test:
            return self.parser.edge_responses(features), True
        return self.parser.edge_model.responses(features), False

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

    def _parse_scale(self, image: np.ndarray, height: float, request: _ScaleRequest, first) -> _ScaleRecord:
        """One scale's parse, reduced to what the mixture and the outputs need (in photo pixels):
        the parse itself, with its maps at the scale's resolution, is dropped on return.
        ``first``: the cascade's first pass at this scale (see :meth:`_scales_to_reparse`)."""
        size = image.shape[:2]
        resized, features, rgb, sizes, responses = (*self._inputs(image, height), None) if first is None else first
        scale = (resized.shape[0] / size[0], resized.shape[1] / size[1])
        truth = None if request.joints is None else _from_photo(request.joints, scale)[None]
        truth_labelled = None if request.labelled is None else np.asarray(request.labelled)[None]
        results = self.parser.parse_features(
            features,
            rgb,
            sizes,
            request.iterations,
            request.num_samples,
            truth,
            truth_labelled,
            request.generator,
            responses,
        )
        final = results[-1]
        return _ScaleRecord(
            factor=scale,
            summary=_ScaleSummary(final, request.entropy),
            log_weight=self._log_weight(request.count, final.model, size, resized.shape[:2]),
            truth=None if final.log_prob is None else float(final.log_prob[0]),
            joints=_to_photo(final.joints, scale),
            axes=_to_photo(final.axes, scale),
            confidence=final.confidence_within(*self.confidence_window).float().cpu(),
            # the final maps are only shown: painted on the coarse grid where there is one
            parse_maps=_resized_maps(shown_parse_maps(self.parser, final, resized.shape[:2]), request.maps_size),
            sample_joints=None if final.samples is None else _to_photo(final.sample_joints, scale),
            sample_axes=None if final.samples is None else _to_photo(final.sample_axes, scale),
        )


def _region(box: np.ndarray, margin: float, size: tuple[int, int]) -> np.ndarray:
    """The pixels ``(x0, y0, x1, y1)`` (``[x0, x1) x [y0, y1)``, int64) of a photo of ``size``
    ``(H, W)`` around ``box`` widened on every side by ``margin`` times its longer side."""
    pad = margin * max(box[2] - box[0], box[3] - box[1])
    x0, y0 = math.floor(box[0] - pad + 0.5), math.floor(box[1] - pad + 0.5)
    x1, y1 = math.ceil(box[2] + pad + 0.5), math.ceil(box[3] + pad + 0.5)
    return np.array([max(x0, 0), max(y0, 0), min(x1, size[1]), min(y1, size[0])], dtype=np.int64)


def _resized_size(size: tuple[int, int], factor: float) -> tuple[int, int]:
    return max(1, round(size[0] * factor)), max(1, round(size[1] * factor))


def _resized(image: np.ndarray, factor: float) -> np.ndarray:
    height, width = _resized_size(image.shape[:2], factor)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)


def _dropped_scale(size: tuple[int, int], factor: float, parts: int, device: torch.device) -> _ScaleRecord:
    resized = _resized_size(size, factor)
    factor = (resized[0] / size[0], resized[1] / size[1])
    return _ScaleRecord(factor, _DroppedScale(parts, device), -math.inf, -math.inf)


def _resized_maps(maps: Tensor, size: tuple[int, int]) -> Tensor:
    """Maps ``(B, K, H, W)`` resized to ``size``, float32 on the CPU."""
    return F.interpolate(maps.float(), size=size, mode="bilinear", align_corners=False).cpu()


def _to_photo(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Points ``(..., 2)`` ``(x, y)`` of a resized image back in the photo's pixels."""
    points = np.asarray(points, dtype=np.float64)
    return (points + 0.5) / np.array([scale[1], scale[0]]) - 0.5


def _from_photo(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Points ``(..., 2)`` ``(x, y)`` of the photo in a resized image's pixels."""
    points = np.asarray(points, dtype=np.float64)
    return (points + 0.5) * np.array([scale[1], scale[0]]) - 0.5


def _mixture_samples(mixture: ScaleMixture, records: list[_ScaleRecord], n: int, generator) -> tuple:
    """``n`` draws of ``(s, L)`` from the mixture: the states ``(n, 1, K, 4)``, keypoints
    ``(n, 1, J, 2)`` and part axes ``(n, 1, K, 2, 2)`` in the photo's pixels (the j-th draw of
    scale s is the j-th sample that scale's parse kept)."""
    drawn = mixture.sample(n, generator)
    picks = list(enumerate(mixture.split(drawn)[0][:, 0].tolist()))
    joints = np.stack([records[s].sample_joints[j] for j, s in picks])
    return drawn, joints, np.stack([records[s].sample_axes[j] for j, s in picks])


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
        joints.append(found.joints[0])
        log_probs.append(float(found.log_prob[0]))
    return {"joints": np.stack(joints), "log_prob": np.array(log_probs)}
