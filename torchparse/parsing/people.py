"""Every person in an image: detections from the posterior's root max-scores.

A tree CRF scores one figure per image, but its max-product pass scores every placement of the
root part: :attr:`~torchparse.PoseDistribution.root_max_scores` is, for each root state, the best
score of any whole figure with its root there. Its peaks are the figures of the image, as the
root filters of part-based detectors are. :func:`detect_people` takes the peaks (local maxima
over positions, the best orientation at each), backtracks the best pose from each
(:meth:`~torchparse.PoseDistribution.best_poses`), boxes it, and keeps the highest-scoring poses
whose boxes overlap no better one by more than ``overlap`` (greedy non-maximum suppression).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.distribution import PoseDistribution
from .model import PoseModel
from .pose import part_axes

__all__ = ["Detection", "box_overlap", "detect_people"]


@dataclass(frozen=True)
class Detection:
    """One person found in an image.

    Attributes:
        score: the best score of a figure with its root at :attr:`root` (unnormalised log-potential,
            nats): the detection score.
        root: the root part's state ``(t, y, x)`` on the model's grid.
        pose: long ``(K, 3)``: the best pose with the root there.
        joints: ``(J, 2)`` its keypoints ``(x, y)`` in the model input's pixels.
        box: ``(4,)`` ``(x0, y0, x1, y1)``: the box around every part (its axis, half its width
            to each side), widened by the margin.

    Convention:
        Pixels ``(x, y)`` of the image the model parsed, as :meth:`~torchparse.PoseModel.decode`.
    """

    score: float
    root: tuple[int, int, int]
    pose: Tensor
    joints: np.ndarray
    box: np.ndarray


def box_overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boxes ``(x0, y0, x1, y1)`` (0 for boxes without area).

    Examples:
        >>> box_overlap(np.array([0.0, 0.0, 2.0, 2.0]), np.array([1.0, 0.0, 3.0, 2.0]))  # 2 of 6
        0.3333333333333333
    """
    width = min(a[2], b[2]) - max(a[0], b[0])
    height = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(width, 0.0) * max(height, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def detect_people(
    distribution: PoseDistribution,
    model: PoseModel,
    max_people: int | None = None,
    threshold: float = -math.inf,
    overlap: float = 0.5,
    candidates: int = 64,
    margin: float = 0.1,
) -> list[list[Detection]]:
    """The people of each image of ``distribution`` (a posterior of ``model``), best first.

    Args:
        distribution: the posterior over a batch of ``B`` images, unaries ``(B, K, T, H', W')``.
        model: the model it comes from (its geometry boxes the poses; its grid gives pixels).
        max_people: at most this many people per image (``None``: every one found).
        threshold: the least detection score kept (nats).
        overlap: a pose is dropped when its box overlaps a better kept one by more than this
            (intersection over union, in ``[0, 1]``).
        candidates: the number of root peaks per image considered, best first.
        margin: each box is widened on every side by this fraction of its larger side.

    Returns:
        ``B`` lists of :class:`Detection`, each sorted by score, best first.

    Raises:
        ValueError: for settings out of range or a distribution whose shape is not the model's.

    Examples:
        >>> import torch
        >>> from torchparse.testing import toy_model
        >>> model = toy_model()  # T = 4, states every 2 pixels
        >>> phi = torch.full((1, 2, 4, 10, 10), -5.0)
        >>> phi[0, 0, 0, 1, 1] = phi[0, 1, 0, 4, 1] = 5.0  # one figure near the top left
        >>> phi[0, 0, 0, 5, 7] = phi[0, 1, 0, 8, 7] = 4.0  # another, lower right
        >>> people = detect_people(model.crf.distribution(phi), model)
        >>> [p.root for p in people[0][:2]], [round(p.score, 1) for p in people[0][:2]]
        ([(0, 1, 1), (0, 5, 7)], [10.0, 8.0])
        >>> len(detect_people(model.crf.distribution(phi), model, max_people=1)[0])
        1
    """
    _check_settings(max_people, overlap, candidates, margin)
    unaries = distribution.unaries
    if unaries.shape[1] != len(model.tree.parts) or unaries.shape[2] != model.num_orientations:
        raise ValueError(
            f"the distribution's unaries {tuple(unaries.shape)} are not of this model "
            f"(K = {len(model.tree.parts)}, T = {model.num_orientations})"
        )
    roots, scores = _root_peaks(distribution.root_max_scores, candidates)
    if roots.shape[0] == 0:
        return [[] for _ in range(unaries.shape[0])]
    poses = distribution.best_poses(roots).cpu()  # (n, B, K, 3)
    lengths = model.geometry.lengths
    axes = part_axes(poses.numpy(), lengths, model.num_orientations, model.stride)  # (n, B, K, 2, 2)
    joints = model.decode(poses)  # (n, B, J, 2)
    found = []
    for b in range(unaries.shape[0]):
        kept: list[Detection] = []
        for j in range(roots.shape[0]):
            score = float(scores[j, b])
            if not score >= threshold or not math.isfinite(score):
                break  # the peaks are sorted: no later one scores more
            box = _box(axes[j, b], model.geometry.widths, margin)
            if all(box_overlap(box, other.box) <= overlap for other in kept):
                root = tuple(int(v) for v in roots[j, b])
                kept.append(Detection(score, root, poses[j, b], joints[j, b], box))
                if max_people is not None and len(kept) == max_people:
                    break
        found.append(kept)
    return found


def _check_settings(max_people, overlap, candidates, margin) -> None:
    if max_people is not None and (isinstance(max_people, bool) or not isinstance(max_people, int) or max_people < 1):
        raise ValueError(f"max_people must be a positive int or None, got {max_people!r}")
    if not 0.0 <= overlap <= 1.0:
        raise ValueError(f"overlap must lie in [0, 1], got {overlap}")
    if isinstance(candidates, bool) or not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"candidates must be a positive int, got {candidates!r}")
    if not margin >= 0.0:
        raise ValueError(f"margin must be >= 0, got {margin}")


def _root_peaks(scores: Tensor, candidates: int) -> tuple[Tensor, Tensor]:
    """The ``n <= candidates`` best local maxima over positions of each image's root scores
    ``(B, T, H', W')`` (the best orientation at each): roots long ``(n, B, 3)`` and their scores
    ``(n, B)``, best first; an image with fewer peaks has ``-inf`` scores in its last rows."""
    best, t = scores.amax(1), scores.argmax(1)  # (B, H', W')
    # a position is a peak when no neighbour scores more; -inf everywhere else
    neighbourhood = F.max_pool2d(best[:, None], 3, stride=1, padding=1)[:, 0]
    peaks = torch.where((best >= neighbourhood) & torch.isfinite(best), best, torch.full_like(best, -math.inf))
    flat = peaks.flatten(1)
    n = min(candidates, flat.shape[1])
    top, index = flat.topk(n, dim=1)  # (B, n)
    width = best.shape[2]
    y, x = index // width, index % width
    orientation = t.flatten(1).gather(1, index)
    roots = torch.stack([orientation, y, x], -1).transpose(0, 1).contiguous()  # (n, B, 3)
    return roots, top.transpose(0, 1).detach().cpu()


def _box(axes: np.ndarray, widths, margin: float) -> np.ndarray:
    """The box ``(x0, y0, x1, y1)`` around parts of axes ``(K, 2, 2)`` and ``widths`` ``(K,)``
    (pixels), widened by ``margin``."""
    half = np.asarray(widths, dtype=np.float64)[:, None, None] / 2
    low, high = (axes - half).reshape(-1, 2).min(0), (axes + half).reshape(-1, 2).max(0)
    pad = margin * float((high - low).max())
    return np.array([low[0] - pad, low[1] - pad, high[0] + pad, high[1] + pad])
