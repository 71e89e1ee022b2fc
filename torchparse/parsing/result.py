"""What a parse gives back: :class:`ParseResult`, one parse of a batch of images (one iteration
of the parser, or a photo searched over scales), computing its values from the distribution it
came from when they are first read, and :func:`shown_parse_maps`, its parse maps as a picture
shows them.

Both are read by the parser (:mod:`torchparse.parsing.parser`, which re-exports them) and by the
scale search (:mod:`torchparse.parsing.scales`, whose :class:`~torchparse.ScaleParse` is a
:class:`ParseResult` with the scales' own values besides). Below both, they let the parser build a
scale search (:meth:`~torchparse.IterativeParser.search_scales`) while the scale search takes its
parser as an argument instead of importing it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from ..core.distribution import CONFIDENCE_WINDOW, StructuredDistribution, part_confidence
from ..core.repulsion import Repulsion, repelled_argmax
from .model import PoseModel
from .pose import part_axes

__all__ = ["ParseResult", "shown_parse_maps"]


class ParseResult:
    """One parse of a batch of ``B`` images: the MAP pose, its keypoints, part axes and
    confidence, samples, parse maps, all in the images' pixels, and the distribution they came
    from.

    :class:`~torchparse.IterativeParser` gives one per iteration (iteration 0: the edge model),
    built on the iteration's :class:`~torchparse.PoseDistribution`: the most likely pose, the
    entropy and the parse maps are computed when first read (each is a whole pass or a
    convolution of every marginal), so that a parse whose intermediate iterations only feed the
    next one pays for them only where they are used. :class:`~torchparse.ScaleSearch` gives a
    :class:`~torchparse.ScaleParse`, the same for one photo over a pyramid of scales.

    Args:
        iteration: 0 for the edge model, ``r >= 1`` for the r-th region re-parse.
        distribution: the parse's P(L | I).
        model: the :class:`~torchparse.PoseModel` whose distribution it is (its states to pixels).
        parse_maps: computes the parse maps when first read.
        label_images: the label images parsed (``None`` for iteration 0).
        samples: poses drawn from ``distribution``, or ``None``.
        log_prob: log P(L_gt | I) of given ground truth, or ``None``.
        repulsion: when given, :attr:`argmax` keeps symmetric limbs apart.
        confidence_window: ``(radius, orientation_radius)`` of :attr:`confidence` (default:
            :data:`~torchparse.core.distribution.CONFIDENCE_WINDOW`).

    Attributes:
        iteration: 0 for the edge model, ``r >= 1`` for the r-th region re-parse.
        distribution: P(L | I) of this parse, a
            :class:`~torchparse.core.distribution.StructuredDistribution` (``None`` in an
            unpickled result, which keeps the values instead).
        log_partition: ``(B,)`` log Z.
        marginals: ``(B, K, T, H', W')`` P(l_i | I).
        argmax: long ``(B, K, 3)`` the most likely pose as ``(t, y, x)`` states; with a
            ``repulsion``, the best pose found with symmetric limbs kept apart
            (:func:`~torchparse.repelled_argmax`). ``map_poses`` is the same (an alias).
        joints: ``(B, J, 2)`` float64 its keypoints ``(x, y)`` in pixels (alias ``map_joints``).
        axes: ``(B, K, 2, 2)`` float64 each part's anchor and far end ``(x, y)`` in pixels
            (alias ``map_axes``).
        confidence: ``(B, K)`` each part's posterior mass near its MAP state
            (:func:`~torchparse.core.distribution.part_confidence` in ``confidence_window``).
        entropy: ``(B,)`` the exact entropy of P(L | I), in nats.
        parse_maps: ``(B, K, H, W)`` eq. 7, from this parse's marginals (0 outside each image).
        label_images: ``(B, G, H, W)`` the label images this iteration parsed (``None`` for 0).
        samples: long ``(n, B, K, 3)`` poses drawn from P(L | I) (``None`` unless asked for).
        sample_joints, sample_axes: ``(n, B, J, 2)`` and ``(n, B, K, 2, 2)`` float64: the
            samples' keypoints and part axes in pixels (``None`` without samples).
        log_prob: ``(B,)`` log P(L_gt | I) of given ground truth (``None`` unless given); parts
            not labelled are marginalised.

    Convention:
        Keypoints and axes are ``(x, y)`` pixels of the images parsed, 0-based.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.testing import toy_parser
        >>> parser = toy_parser()
        >>> model = parser.edge_model
        >>> results = parser([e.image for e in SyntheticFigures(2, image_size=(24, 20), part_tree=model.tree)])
        >>> [r.iteration for r in results], results[0].label_images is None, results[1].label_images.shape
        ([0, 1], True, torch.Size([2, 2, 24, 20]))
        >>> last = results[-1]
        >>> last.marginals.shape, last.argmax.shape, last.joints.shape  # (B, K, T, H', W'), (B, K, 3), (B, J, 2)
        (torch.Size([2, 2, 4, 12, 10]), torch.Size([2, 2, 3]), (2, 3, 2))
        >>> last.axes.shape, last.confidence.shape, last.map_joints is last.joints
        ((2, 2, 2, 2), torch.Size([2, 2]), True)
        >>> bool(torch.allclose(last.marginals.sum((2, 3, 4)), torch.ones(2, 2)))  # each part's map sums to 1
        True
        >>> last.log_partition.shape, bool((last.entropy > 0).all()), last.parse_maps.shape
        (torch.Size([2]), True, torch.Size([2, 2, 24, 20]))
    """

    def __init__(
        self,
        iteration: int,
        distribution: StructuredDistribution | None,
        model: PoseModel | None,
        parse_maps: Callable[[], Tensor] | None,
        label_images: Tensor | None = None,
        samples: Tensor | None = None,
        log_prob: Tensor | None = None,
        repulsion: Repulsion | None = None,
        confidence_window: tuple[int, int | None] = CONFIDENCE_WINDOW,
    ) -> None:
        self.iteration = iteration
        self.repulsion = repulsion
        self.distribution = distribution
        self.model = model
        self.label_images = label_images
        self.samples = samples
        self.log_prob = log_prob
        self.confidence_window = confidence_window
        self._parse_maps = parse_maps
        self._values: dict[str, Tensor | np.ndarray | None] = {}

    def _value(self, name: str, compute: Callable[[], Tensor | np.ndarray | None]):
        if name not in self._values:
            with torch.inference_mode():
                self._values[name] = compute()
        return self._values[name]

    @property
    def log_partition(self) -> Tensor:
        """``(B,)`` log Z."""
        return self._value("log_partition", lambda: self.distribution.log_partition)

    @property
    def marginals(self) -> Tensor:
        """``(B, K, T, H', W')`` P(l_i | I)."""
        return self._value("marginals", lambda: self.distribution.marginals)

    @property
    def argmax(self) -> Tensor:
        """Long ``(B, K, 3)``: the most likely pose (max-product, on first access; with a
        ``repulsion``, :func:`~torchparse.repelled_argmax`)."""
        rep = self.repulsion
        best = (lambda: self.distribution.argmax) if rep is None else (lambda: repelled_argmax(self.distribution, rep))
        return self._value("argmax", best)

    @property
    def map_poses(self) -> Tensor:
        """:attr:`argmax` (an alias of the canonical name, kept for one release)."""
        return self.argmax

    @property
    def joints(self) -> np.ndarray:
        """``(B, J, 2)`` float64: the keypoints ``(x, y)`` of :attr:`argmax`, in pixels."""
        return self._value("joints", lambda: self.model.decode(self.argmax))

    @property
    def map_joints(self) -> np.ndarray:
        """:attr:`joints` (an alias, kept for one release)."""
        return self.joints

    @property
    def axes(self) -> np.ndarray:
        """``(B, K, 2, 2)`` float64: each part's anchor and far end ``(x, y)`` in :attr:`argmax`,
        in pixels (:func:`~torchparse.parsing.pose.part_axes`)."""
        return self._value("axes", lambda: self._axes(self.argmax))

    @property
    def map_axes(self) -> np.ndarray:
        """:attr:`axes` (an alias, kept for one release)."""
        return self.axes

    def _axes(self, poses: Tensor) -> np.ndarray:
        model = self.model
        return part_axes(poses.cpu().numpy(), model.geometry.lengths, model.num_orientations, model.stride)

    @property
    def confidence(self) -> Tensor:
        """``(B, K)``: each part's confidence in its state in :attr:`argmax`, within the
        ``confidence_window`` (:meth:`confidence_within`)."""
        return self._value("confidence", lambda: self.confidence_within(*self.confidence_window))

    def confidence_within(
        self, radius: int = CONFIDENCE_WINDOW[0], orientation_radius: int | None = CONFIDENCE_WINDOW[1]
    ) -> Tensor:
        """``(B, K)`` :func:`~torchparse.core.distribution.part_confidence` of :attr:`marginals`
        at :attr:`argmax`: each part's posterior mass within ``radius`` grid cells and
        ``orientation_radius`` orientation steps of its MAP state (by default
        :data:`~torchparse.core.distribution.CONFIDENCE_WINDOW`)."""
        with torch.inference_mode():
            return part_confidence(self.marginals, self.argmax, radius, orientation_radius)

    @property
    def entropy(self) -> Tensor:
        """``(B,)`` the exact entropy of P(L | I) in nats (on first access)."""
        return self._value("entropy", lambda: self.distribution.entropy())

    @property
    def parse_maps(self) -> Tensor:
        """``(B, K, H, W)``: eq. 7 from :attr:`marginals` (on first access), 0 outside each image."""
        return self._value("parse_maps", self._parse_maps)

    @property
    def sample_joints(self) -> np.ndarray | None:
        """``(n, B, J, 2)`` float64: the keypoints of :attr:`samples` in pixels (``None`` without)."""
        return self._value("sample_joints", lambda: None if self.samples is None else self._decode_samples())

    @property
    def sample_axes(self) -> np.ndarray | None:
        """``(n, B, K, 2, 2)`` float64: the part axes of :attr:`samples` in pixels (``None`` without)."""
        return self._value("sample_axes", lambda: None if self.samples is None else self._axes(self.samples))

    def _decode_samples(self) -> np.ndarray:
        joints = self.model.decode(self.samples.flatten(0, 1))  # (n B, J, 2)
        return joints.reshape(*self.samples.shape[:2], *joints.shape[1:])

    def __getstate__(self) -> dict:
        """Everything but the entropy computed (a pickled result carries values, not the models
        and distribution behind them)."""
        _ = self.log_partition, self.marginals, self.joints, self.axes, self.parse_maps
        _ = self.sample_joints, self.sample_axes
        return {**self.__dict__, "distribution": None, "model": None, "_parse_maps": None}

    def __repr__(self) -> str:
        shape = tuple(self.marginals.shape)
        return f"ParseResult(iteration={self.iteration}, marginals={shape}, log_partition={self.log_partition})"


def shown_parse_maps(parser: nn.Module, result: ParseResult, image_size: tuple[int, int]) -> Tensor:
    """Parse maps ``(B, K, H, W)`` of ``result`` for a picture: painted on the edge model's coarse
    grid and resized when it has a feature module and the result's marginals share that grid (a
    region model's exact full-resolution painting, eq. 7, costs more than its whole parse on a
    large image and differs by a blur of the feature stride), else :attr:`ParseResult.parse_maps`.
    ``parser`` is the :class:`~torchparse.IterativeParser` that gave ``result``.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.parsing.result import shown_parse_maps
        >>> parser = tp.pretrained("people")
        >>> image = SyntheticFigures(1, image_size=(160, 120))[0].image
        >>> final = parser([image])[-1]
        >>> maps = shown_parse_maps(parser, final, (160, 120))
        >>> maps.shape, round(float((maps - final.parse_maps).abs().mean()), 2)  # close to the exact maps
        (torch.Size([1, 10, 160, 120]), 0.0)
    """
    edge = parser.edge_model
    if (
        result.iteration > 0
        and edge.feature_stride > 1
        and tuple(result.marginals.shape[-2:]) == edge.grid_size(*image_size)
    ):
        with torch.inference_mode():
            return edge.parse_maps(result.marginals, image_size)
    return result.parse_maps
