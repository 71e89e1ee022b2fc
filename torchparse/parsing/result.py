"""What a parse gives back: :class:`ParseResult`, one iteration's parse of a batch, computing its
values from the iteration's distribution when they are first read, and :func:`shown_parse_maps`,
its parse maps as a picture shows them.

Both are read by the parser (:mod:`torchparse.parsing.parser`, which re-exports them) and by the
scale search (:mod:`torchparse.parsing.scales`). Below both, they let the parser build a scale
search (:meth:`~torchparse.IterativeParser.search_scales`) while the scale search takes its
parser as an argument instead of importing it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from ..core.distribution import PoseDistribution
from ..core.repulsion import Repulsion, repelled_argmax

__all__ = ["ParseResult", "shown_parse_maps"]


class ParseResult:
    """One iteration's parse of a batch of ``B`` images (iteration 0: the edge model).

    Built on the iteration's :class:`~torchparse.PoseDistribution`: the most likely pose, the
    entropy and the parse maps are computed when first read (each is a whole pass or a
    convolution of every marginal), so that a parse whose intermediate iterations only feed the
    next one pays for them only where they are used.

    Attributes:
        iteration: 0 for the edge model, ``r >= 1`` for the r-th region re-parse.
        distribution: P(L | I) of this iteration (``None`` in an unpickled result, which keeps
            the values instead).
        log_partition: ``(B,)`` log Z.
        marginals: ``(B, K, T, H', W')`` P(l_i | I).
        map_poses: long ``(B, K, 3)`` the most likely pose as ``(t, y, x)`` states; with a
            ``repulsion``, the best pose found with symmetric limbs kept apart
            (:func:`~torchparse.repelled_argmax`).
        map_joints: ``(B, J, 2)`` float64 its keypoints ``(x, y)`` in pixels.
        entropy: ``(B,)`` the exact entropy of P(L | I), in nats.
        parse_maps: ``(B, K, H, W)`` eq. 7, from this iteration's marginals (0 outside each image).
        label_images: ``(B, G, H, W)`` the label images this iteration parsed (``None`` for 0).
        samples: long ``(n, B, K, 3)`` poses drawn from P(L | I) (``None`` unless asked for).
        log_prob: ``(B,)`` log P(L_gt | I) of given ground truth (``None`` unless given); parts
            not labelled are marginalised.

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
        >>> last.marginals.shape, last.map_poses.shape, last.map_joints.shape  # (B, K, T, H', W'), (B, K, 3), (B, J, 2)
        (torch.Size([2, 2, 4, 12, 10]), torch.Size([2, 2, 3]), (2, 3, 2))
        >>> bool(torch.allclose(last.marginals.sum((2, 3, 4)), torch.ones(2, 2)))  # each part's map sums to 1
        True
        >>> last.log_partition.shape, bool((last.entropy > 0).all()), last.parse_maps.shape
        (torch.Size([2]), True, torch.Size([2, 2, 24, 20]))
    """

    def __init__(
        self,
        iteration: int,
        distribution: PoseDistribution,
        decode: Callable[[Tensor], np.ndarray],
        parse_maps: Callable[[], Tensor],
        label_images: Tensor | None = None,
        samples: Tensor | None = None,
        log_prob: Tensor | None = None,
        repulsion: Repulsion | None = None,
    ) -> None:
        self.iteration = iteration
        self.repulsion = repulsion
        self.distribution: PoseDistribution | None = distribution
        self.label_images = label_images
        self.samples = samples
        self.log_prob = log_prob
        self._decode = decode
        self._parse_maps = parse_maps
        self._values: dict[str, Tensor | np.ndarray] = {}

    def _value(self, name: str, compute: Callable[[], Tensor | np.ndarray]):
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
    def map_poses(self) -> Tensor:
        """Long ``(B, K, 3)``: the most likely pose (max-product, on first access; with a
        ``repulsion``, :func:`~torchparse.repelled_argmax`)."""
        rep = self.repulsion
        best = (lambda: self.distribution.argmax) if rep is None else (lambda: repelled_argmax(self.distribution, rep))
        return self._value("map_poses", best)

    @property
    def map_joints(self) -> np.ndarray:
        """``(B, J, 2)`` float64: the keypoints ``(x, y)`` of :attr:`map_poses`, in pixels."""
        return self._value("map_joints", lambda: self._decode(self.map_poses))

    @property
    def entropy(self) -> Tensor:
        """``(B,)`` the exact entropy of P(L | I) in nats (on first access)."""
        return self._value("entropy", lambda: self.distribution.entropy)

    @property
    def parse_maps(self) -> Tensor:
        """``(B, K, H, W)``: eq. 7 from :attr:`marginals` (on first access), 0 outside each image."""
        return self._value("parse_maps", self._parse_maps)

    def __getstate__(self) -> dict:
        """Everything but the entropy computed (a pickled result carries values, not the models
        and distribution behind them)."""
        _ = self.log_partition, self.marginals, self.map_joints, self.parse_maps
        return {**self.__dict__, "distribution": None, "_decode": None, "_parse_maps": None}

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
