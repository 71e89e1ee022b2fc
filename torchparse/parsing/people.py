"""Every person in an image: detections from the posterior's root max-scores.

A tree CRF scores one figure per image, but its max-product pass scores every placement of the
root part: :attr:`~torchparse.PoseDistribution.root_max_scores` is, for each root state, the best
score of any whole figure with its root there. Its peaks are the figures of the image, as the
root filters of part-based detectors are. :func:`detect_people` takes the peaks (local maxima
over positions, the best orientation at each), backtracks the best pose from each
(:meth:`~torchparse.PoseDistribution.best_poses`), boxes it, and keeps the highest-scoring poses
whose boxes neither overlap a better one by more than ``overlap`` (intersection over union) nor
lie inside one by more than ``containment`` (intersection over the smaller box): greedy
non-maximum suppression, :func:`suppress`. The second rule drops the partial figures inside a
person's box (an arm and a leg of the same person, scored as a small figure of their own), whose
union with the person's box is too large for the first.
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

__all__ = ["Detection", "box_containment", "box_overlap", "clashes", "detect_people", "suppress"]

# The default of detect_people's containment (and of the scale search's): chosen with the scale
# search on validation canvases (bench/crowds.py, PARSE 81..100 and LSP 901..1000; see docs/usage.md).
CONTAINMENT = 0.6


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


def box_containment(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over the smaller box's area of two boxes ``(x0, y0, x1, y1)``: 1 when one
    lies inside the other (0 when either has no area).

    Examples:
        >>> box_containment(np.array([0.0, 0.0, 4.0, 4.0]), np.array([1.0, 1.0, 2.0, 3.0]))  # inside
        1.0
        >>> box_containment(np.array([0.0, 0.0, 2.0, 2.0]), np.array([1.0, 0.0, 3.0, 2.0]))  # 2 of 4
        0.5
    """
    width = min(a[2], b[2]) - max(a[0], b[0])
    height = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(width, 0.0) * max(height, 0.0)
    smaller = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return float(inter / smaller) if smaller > 0 else 0.0


def clashes(box: np.ndarray, others, overlap: float, containment: float) -> bool:
    """Whether ``box`` overlaps one of the boxes ``others`` by more than ``overlap``
    (:func:`box_overlap`) or the two lie inside each other by more than ``containment``
    (:func:`box_containment`): the rule by which :func:`suppress` drops a box.

    Examples:
        >>> person, arm = np.array([0.0, 0.0, 10.0, 20.0]), np.array([1.0, 2.0, 4.0, 10.0])
        >>> clashes(arm, [person], overlap=0.5, containment=0.8), clashes(arm, [person], 0.5, 1.0)
        (True, False)
    """
    return any(box_overlap(box, other) > overlap or box_containment(box, other) > containment for other in others)


def suppress(
    boxes: np.ndarray,
    scores: np.ndarray,
    overlap: float = 0.5,
    containment: float = CONTAINMENT,
    max_people: int | None = None,
) -> list[int]:
    """Greedy non-maximum suppression: the boxes kept, best first.

    The boxes are taken by decreasing score (equal scores in their given order); each is kept
    unless it overlaps a kept one by more than ``overlap`` (:func:`box_overlap`) or the two lie
    inside each other by more than ``containment`` (:func:`box_containment`), until
    ``max_people`` are kept.

    Args:
        boxes: ``(D, 4)`` boxes ``(x0, y0, x1, y1)``.
        scores: ``(D,)`` their scores, higher is better.
        overlap: the largest intersection over union with a kept box, in ``[0, 1]``.
        containment: the largest intersection over the smaller box with a kept box, in ``[0, 1]``.
        max_people: at most this many kept (``None``: no limit).

    Returns:
        The indices of the boxes kept, by decreasing score.

    Examples:
        >>> boxes = np.array([[0.0, 0, 10, 20], [1, 10, 5, 19], [20, 0, 30, 20]])  # the second inside the first
        >>> suppress(boxes, np.array([3.0, 2.0, 1.0]), containment=1.0)  # intersection over union alone: 0.18
        [0, 1, 2]
        >>> suppress(boxes, np.array([3.0, 2.0, 1.0]), containment=0.8)
        [0, 2]
    """
    _check_settings(max_people, overlap, 1, 0.0, containment)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ValueError(f"{len(boxes)} boxes but {len(scores)} scores")
    kept: list[int] = []
    for i in np.argsort(-scores, kind="stable").tolist():
        if max_people is not None and len(kept) == max_people:
            break
        if not clashes(boxes[i], [boxes[j] for j in kept], overlap, containment):
            kept.append(i)
    return kept


def detect_people(
    distribution: PoseDistribution,
    model: PoseModel,
    max_people: int | None = None,
    threshold: float = -math.inf,
    overlap: float = 0.5,
    candidates: int = 64,
    margin: float = 0.1,
    containment: float = CONTAINMENT,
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
        containment: a pose is also dropped when its box and a better kept one lie inside each
            other by more than this (intersection over the smaller box, in ``[0, 1]``; 1: never).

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
    _check_settings(max_people, overlap, candidates, margin, containment)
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
        # the peaks are sorted: those above the threshold come first
        above = [j for j in range(roots.shape[0]) if math.isfinite(float(scores[j, b])) and scores[j, b] >= threshold]
        boxes = np.array([_box(axes[j, b], model.geometry.widths, margin) for j in above]).reshape(-1, 4)
        kept = suppress(boxes, scores[above, b].numpy(), overlap, containment, max_people)
        found.append(
            [
                Detection(float(scores[j, b]), tuple(int(v) for v in roots[j, b]), poses[j, b], joints[j, b], boxes[i])
                for i, j in ((i, above[i]) for i in kept)
            ]
        )
    return found


def _check_settings(max_people, overlap, candidates, margin, containment) -> None:
    if max_people is not None and (isinstance(max_people, bool) or not isinstance(max_people, int) or max_people < 1):
        raise ValueError(f"max_people must be a positive int or None, got {max_people!r}")
    if not 0.0 <= overlap <= 1.0:
        raise ValueError(f"overlap must lie in [0, 1], got {overlap}")
    if not 0.0 <= containment <= 1.0:
        raise ValueError(f"containment must lie in [0, 1], got {containment}")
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
