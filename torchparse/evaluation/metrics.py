"""Pose-estimation scores: strict PCP over sticks, PCK, and the paper's perplexity-style score.

Poses are ``(x, y)`` keypoints in pixels, in any consistent coordinate frame (prediction and
ground truth in the same one). Every function takes NumPy arrays or torch tensors (moved to the
CPU and read as float64) and returns NumPy arrays or plain Python numbers.

Each per-item score comes back as two boolean arrays of the same shape, ``correct`` and
``valid``: ``valid`` says whether the item could be scored at all (its ground truth is labelled)
and ``correct`` is False wherever ``valid`` is. Percentages are then ``correct.sum() / valid.sum()``
over whatever the caller groups by; :func:`summarize_pcp` and :func:`summarize_pck` do that per
stick / joint and overall.

For images of several people, :func:`match_detections` matches a detector's boxes to the true
people's, and :func:`score_crowds` gives detection recall, precision and average precision and
the strict PCP of each person, per number of people per image.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..core.part_tree import PartTree
from ..core.skeleton import PARSE_JOINTS

__all__ = [
    "PARSE_STICKS",
    "Detections",
    "Stick",
    "average_precision",
    "box_iou",
    "double_counting",
    "limb_end_pairs",
    "match_detections",
    "matched_pcp",
    "mirror_pairs",
    "pck",
    "perplexity_score",
    "precision_recall",
    "score_crowds",
    "sticks_from_part_tree",
    "strict_pcp",
    "summarize_double_counting",
    "summarize_pck",
    "summarize_pcp",
]

logger = logging.getLogger(__name__)

ArrayLike = np.ndarray | torch.Tensor | Sequence


@dataclass(frozen=True)
class Stick:
    """A stick (limb segment) between two ends, each the mean of one or more joints.

    Attributes:
        name: stick name.
        a: joint indices averaged for end ``a`` (the proximal end for the built-in sticks).
        b: joint indices averaged for end ``b``.

    Examples:
        >>> from torchparse.evaluation.metrics import PARSE_STICKS, Stick
        >>> PARSE_STICKS[0]  # shoulder midpoint (joints 9, 8) to hip midpoint (joints 3, 2)
        Stick(name='torso', a=(9, 8), b=(3, 2))
        >>> Stick("tail", (0,), ())
        Traceback (most recent call last):
            ...
        ValueError: stick 'tail' needs at least one joint at each end, got a=(0,), b=()
    """

    name: str
    a: tuple[int, ...]
    b: tuple[int, ...]

    def __post_init__(self) -> None:
        if not self.a or not self.b:
            raise ValueError(f"stick {self.name!r} needs at least one joint at each end, got a={self.a}, b={self.b}")
        if any(int(j) != j or j < 0 for j in (*self.a, *self.b)):
            raise ValueError(f"stick {self.name!r} has joint indices that are not non-negative integers")


def _j(name: str) -> int:
    return PARSE_JOINTS.index(name)


def _limb(side: str, segment: str, a: str, b: str) -> Stick:
    return Stick(f"{side}_{segment}", (_j(f"{side}_{a}"),), (_j(f"{side}_{b}"),))


# The ten sticks of strict PCP over the 14 PARSE / LSP joints, in the order of the 10-part human
# (``HUMAN10_NAMES``). The torso runs from the shoulder midpoint to the hip midpoint (the PCP
# convention; the part tree's torso starts at the neck instead).
PARSE_STICKS: tuple[Stick, ...] = (
    Stick("torso", (_j("left_shoulder"), _j("right_shoulder")), (_j("left_hip"), _j("right_hip"))),
    Stick("head", (_j("neck"),), (_j("head_top"),)),
    _limb("left", "upper_arm", "shoulder", "elbow"),
    _limb("left", "lower_arm", "elbow", "wrist"),
    _limb("right", "upper_arm", "shoulder", "elbow"),
    _limb("right", "lower_arm", "elbow", "wrist"),
    _limb("left", "upper_leg", "hip", "knee"),
    _limb("left", "lower_leg", "knee", "ankle"),
    _limb("right", "upper_leg", "hip", "knee"),
    _limb("right", "lower_leg", "knee", "ankle"),
)


def sticks_from_part_tree(tree: PartTree) -> tuple[Stick, ...]:
    """One stick per part of ``tree``, from its proximal end (``a``) to its distal end (``b``).

    For objects without a standard stick set (e.g. horses). Note that for
    :meth:`PartTree.human10` this differs from :data:`PARSE_STICKS` in the torso, which the part
    tree starts at the neck.

    Args:
        tree: the part tree; joint indices refer to ``tree.keypoints``.

    Returns:
        ``K`` sticks in the tree's part order, named like the parts.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.evaluation.metrics import PARSE_STICKS, sticks_from_part_tree
        >>> sticks = sticks_from_part_tree(tp.PartTree.human10())
        >>> sticks[0], sticks[1] == PARSE_STICKS[1]  # the torso starts at the neck (joint 12)
        (Stick(name='torso', a=(12,), b=(3, 2)), True)
    """
    index = {name: j for j, name in enumerate(tree.keypoints)}
    return tuple(
        Stick(p.name, tuple(index[k] for k in p.proximal), tuple(index[k] for k in p.distal)) for p in tree.parts
    )


# -- input handling ---------------------------------------------------------------------------------


def _as_float(x: ArrayLike, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{what} must be a numeric array or tensor, got {type(x).__name__}") from error


def _as_bool(x: ArrayLike, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if x.dtype != np.bool_:
        raise TypeError(f"{what} must be a boolean array or tensor, got dtype {x.dtype}")
    return x


def _poses(pred: ArrayLike, gt: ArrayLike, labelled: ArrayLike | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked ``pred``, ``gt`` ``(N, J, 2)`` and ``known`` ``(N, J)`` (labelled and finite in gt)."""
    pred, gt = _as_float(pred, "pred"), _as_float(gt, "gt")
    if gt.ndim != 3 or gt.shape[-1] != 2:
        raise ValueError(f"gt must have shape (N, J, 2) holding (x, y), got {gt.shape}")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape (N, J, 2), got {pred.shape} and {gt.shape}")
    known = np.isfinite(gt).all(-1)
    if labelled is not None:
        labelled = _as_bool(labelled, "labelled")
        if labelled.shape != gt.shape[:2]:
            raise ValueError(f"labelled must have shape (N, J) = {gt.shape[:2]}, got {labelled.shape}")
        known &= labelled
    return pred, gt, known


def _check_sticks(sticks: Sequence[Stick], num_joints: int) -> None:
    if len(sticks) == 0:
        raise ValueError("sticks must not be empty")
    for s in sticks:
        if not isinstance(s, Stick):
            raise TypeError(f"sticks must be Stick objects, got {type(s).__name__}")
        bad = [j for j in (*s.a, *s.b) if j >= num_joints]
        if bad:
            raise ValueError(f"stick {s.name!r} uses joints {bad}, but the poses have only {num_joints} joints")


# -- PCP ----------------------------------------------------------------------------------------------


def strict_pcp(
    pred: ArrayLike,
    gt: ArrayLike,
    sticks: Sequence[Stick] = PARSE_STICKS,
    labelled: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Strict PCP (percentage of correct parts), per image and stick.

    A stick is correct when BOTH predicted ends lie within ``0.5 x`` the ground-truth stick length
    of the corresponding ground-truth ends (distance ``<=`` the threshold): predicted end ``a``
    is compared with true end ``a`` and predicted ``b`` with true ``b``; a prediction with its ends
    swapped is not forgiven. An end made of several joints (the torso's shoulder and hip
    midpoints) is their mean, in the prediction and the ground truth alike.

    Args:
        pred: ``(N, J, 2)`` predicted joints ``(x, y)``; a non-finite predicted end counts as wrong.
        gt: ``(N, J, 2)`` ground-truth joints ``(x, y)``; ``nan`` marks an unlabelled joint.
        sticks: the ``S`` sticks (default: the ten PARSE / LSP sticks).
        labelled: optional ``(N, J)`` bool, False for unlabelled ground-truth joints (in addition
            to ``nan`` coordinates). Occluded but labelled joints should stay True.

    Returns:
        ``correct`` and ``valid``, both ``(N, S)`` bool. ``valid`` is False for sticks with an
        unlabelled ground-truth joint at either end; such sticks are never ``correct``. Per-stick
        and overall scores are ``correct.sum() / valid.sum()`` over the images (and sticks), as
        :func:`summarize_pcp` computes.

    Raises:
        ValueError: for inconsistent shapes or sticks that name joints beyond ``J``.
        TypeError: for non-numeric poses or a non-boolean ``labelled``.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import strict_pcp
        >>> gt = np.arange(28.0).reshape(1, 14, 2) * 10  # one image, the 14 PARSE joints
        >>> pred = gt.copy()
        >>> pred[0, 13] += 100  # the head top far off: the head stick is wrong
        >>> correct, valid = strict_pcp(pred, gt)
        >>> correct.shape, correct[0].tolist()[:3], int(correct.sum()), bool(valid.all())
        ((1, 10), [True, False, True], 9, True)
    """
    pred, gt, known = _poses(pred, gt, labelled)
    _check_sticks(sticks, gt.shape[1])
    a_idx = [list(s.a) for s in sticks]
    b_idx = [list(s.b) for s in sticks]

    def ends(points: np.ndarray, idx: list[list[int]]) -> np.ndarray:  # (N, S, 2)
        return np.stack([points[:, i, :].mean(1) for i in idx], 1)

    valid = np.stack([known[:, a + b].all(1) for a, b in zip(a_idx, b_idx, strict=True)], 1)
    gt_a, gt_b = ends(gt, a_idx), ends(gt, b_idx)
    pred_a, pred_b = ends(pred, a_idx), ends(pred, b_idx)
    with np.errstate(invalid="ignore"):
        threshold = 0.5 * np.linalg.norm(gt_b - gt_a, axis=-1)
        hit_a = np.linalg.norm(pred_a - gt_a, axis=-1) <= threshold
        hit_b = np.linalg.norm(pred_b - gt_b, axis=-1) <= threshold
    correct = hit_a & hit_b & valid
    return correct, valid


def _summarize(correct: ArrayLike, valid: ArrayLike, names: Sequence[str], what: str) -> dict[str, float]:
    correct, valid = _as_bool(correct, "correct"), _as_bool(valid, "valid")
    if correct.ndim != 2 or correct.shape != valid.shape:
        raise ValueError(f"correct and valid must both have shape (N, {what}), got {correct.shape} and {valid.shape}")
    if len(names) != correct.shape[1]:
        raise ValueError(f"names must have one entry per column ({correct.shape[1]}), got {len(names)}")
    if "overall" in names or len(set(names)) != len(names):
        raise ValueError(f"names must be unique and must not be 'overall', got {list(names)}")
    if bool((correct & ~valid).any()):
        raise ValueError("correct is True where valid is False: pass the pair returned by the metric")
    hits, counts = correct.sum(0), valid.sum(0)
    out = {n: (100.0 * float(h) / float(c) if c else math.nan) for n, h, c in zip(names, hits, counts, strict=True)}
    total = int(counts.sum())
    out["overall"] = 100.0 * float(hits.sum()) / total if total else math.nan
    empty = [n for n, c in zip(names, counts, strict=True) if not c]
    if empty:
        logger.warning("no labelled ground truth for %s: their scores are nan", empty)
    return out


def _names(names: Sequence[str] | Sequence[Stick]) -> list[str]:
    return [n.name if isinstance(n, Stick) else str(n) for n in names]


def summarize_pcp(
    correct: ArrayLike, valid: ArrayLike, names: Sequence[str] | Sequence[Stick] = PARSE_STICKS
) -> dict[str, float]:
    """Per-stick and overall PCP in percent from :func:`strict_pcp`'s ``(correct, valid)``.

    Args:
        correct: ``(N, S)`` bool.
        valid: ``(N, S)`` bool.
        names: ``S`` stick names, or the sticks themselves (default: the PARSE sticks).

    Returns:
        ``{name: percent}`` per stick, where ``percent = 100 * correct / valid`` counted over the
        images in which that stick is labelled, plus ``"overall"``: all correct sticks over all
        valid sticks pooled (this equals the mean of the per-stick values when every stick is
        labelled in every image). A stick with no valid instance scores ``nan`` (and is logged).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import strict_pcp, summarize_pcp
        >>> gt = np.arange(28.0).reshape(1, 14, 2) * 10
        >>> pred = gt.copy()
        >>> pred[0, 13] += 100  # the head top far off
        >>> scores = summarize_pcp(*strict_pcp(pred, gt))
        >>> len(scores), scores["torso"], scores["head"], scores["overall"]  # 10 sticks and "overall"
        (11, 100.0, 0.0, 90.0)
    """
    return _summarize(correct, valid, _names(names), "S")


# -- PCK ----------------------------------------------------------------------------------------------


def pck(
    pred: ArrayLike, gt: ArrayLike, labelled: ArrayLike | None = None, alpha: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """PCK: a joint is correct within ``alpha x max(height, width)`` of its ground truth.

    The box is the tight axis-aligned box around the labelled ground-truth joints of that image
    (its height is ``max y - min y``, no pixel added); a distance equal to the threshold counts
    as correct. An image with a single labelled joint has a box of size 0, so only an exact hit
    counts.

    Args:
        pred: ``(N, J, 2)`` predicted joints ``(x, y)``; non-finite predictions count as wrong.
        gt: ``(N, J, 2)`` ground-truth joints ``(x, y)``; ``nan`` marks an unlabelled joint.
        labelled: optional ``(N, J)`` bool, False for unlabelled ground-truth joints.
        alpha: the fraction of the box size, positive.

    Returns:
        ``correct`` and ``valid``, both ``(N, J)`` bool; ``valid`` is False for unlabelled joints,
        which are never ``correct``. Summarize with :func:`summarize_pck`.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import pck
        >>> gt = np.array([[[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]]])  # a 10 x 20 box: threshold 0.1 * 20 = 2
        >>> pred = gt + [[[2.0, 0.0], [0.0, 1.0], [0.0, 3.0]]]
        >>> correct, valid = pck(pred, gt, alpha=0.1)
        >>> correct.tolist(), valid.tolist()  # 2 pixels off still counts
        ([[True, True, False]], [[True, True, True]])
    """
    if not alpha > 0:
        raise ValueError(f"alpha must be positive, got {alpha}")
    pred, gt, known = _poses(pred, gt, labelled)
    lo = np.where(known[..., None], gt, np.inf).min(1)  # (N, 2)
    hi = np.where(known[..., None], gt, -np.inf).max(1)
    size = np.where(known.any(1), (hi - lo).max(-1), np.nan)  # (N,), nan for images with nothing labelled
    with np.errstate(invalid="ignore"):
        correct = np.linalg.norm(pred - gt, axis=-1) <= alpha * size[:, None]
    return correct & known, known


def summarize_pck(correct: ArrayLike, valid: ArrayLike, names: Sequence[str] = PARSE_JOINTS) -> dict[str, float]:
    """Per-joint and overall PCK in percent from :func:`pck`'s ``(correct, valid)``.

    Args:
        correct: ``(N, J)`` bool.
        valid: ``(N, J)`` bool.
        names: ``J`` joint names (default: the 14 PARSE joints).

    Returns:
        ``{name: percent}`` per joint over the images where it is labelled, and ``"overall"``
        pooled over all valid joints; ``nan`` where nothing is valid.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import summarize_pck
        >>> correct = np.array([[True, True, False], [True, False, False]])
        >>> valid = np.array([[True, True, True], [True, True, False]])  # joint c unlabelled in image 1
        >>> summarize_pck(correct, valid, names=["a", "b", "c"])
        {'a': 100.0, 'b': 50.0, 'c': 0.0, 'overall': 60.0}
    """
    return _summarize(correct, valid, _names(names), "J")


# -- double counting ----------------------------------------------------------------------------------


def mirror_pairs(keypoints: Sequence[str], keypoint_mirror: Sequence[int]) -> dict[str, tuple[int, int]]:
    """The left-right pairs of a skeleton's keypoints, named by what they share.

    A pair is ``(j, keypoint_mirror[j])`` for every keypoint that a horizontal flip sends to
    another one; its name drops ``left`` / ``right`` from the first keypoint's name (``ankles``
    for ``right_ankle`` and ``left_ankle``), or joins both names with ``/`` when that leaves
    nothing shared.

    Examples:
        >>> from torchparse.core.skeleton import PARSE_JOINTS, PARSE_MIRROR
        >>> from torchparse.evaluation.metrics import mirror_pairs
        >>> mirror_pairs(PARSE_JOINTS, PARSE_MIRROR)
        {'ankles': (0, 5), 'knees': (1, 4), 'hips': (2, 3), 'wrists': (6, 11), 'elbows': (7, 10), 'shoulders': (8, 9)}
    """
    pairs = {}
    for j, k in enumerate(keypoint_mirror):
        if j < k:
            shared = _without_side(keypoints[j])
            name = (
                f"{shared}s" if shared and shared == _without_side(keypoints[k]) else f"{keypoints[j]}/{keypoints[k]}"
            )
            pairs[name] = (j, int(k))
    return pairs


def limb_end_pairs(tree: PartTree) -> dict[str, tuple[int, int]]:
    """The :func:`mirror_pairs` whose keypoints are each placed by a part of their own: the sole
    distal keypoint of a part (the human's knees, ankles, elbows and wrists; not the hips, both
    ends of the one torso, nor the shoulders, which no part ends at).

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.evaluation.metrics import limb_end_pairs
        >>> limb_end_pairs(tp.PartTree.human10())
        {'ankles': (0, 5), 'knees': (1, 4), 'wrists': (6, 11), 'elbows': (7, 10)}
    """
    ends = {tree.keypoints.index(part.distal[0]) for part in tree.parts if len(part.distal) == 1}
    pairs = mirror_pairs(tree.keypoints, tree.keypoint_mirror)
    return {name: (a, b) for name, (a, b) in pairs.items() if a in ends and b in ends}


def _without_side(name: str) -> str:
    return re.sub(r"(?:^|_)(?:left|right)(?:_|$)", "", name)


def double_counting(
    pred: ArrayLike,
    gt: ArrayLike,
    pairs: dict[str, tuple[int, int]],
    labelled: ArrayLike | None = None,
    fraction: float = 0.2,
    min_distance: float = 20.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Double counting: the two joints of a left-right pair predicted on top of each other.

    A pair ``(a, b)`` of an image is double counted when its predicted joints lie closer than
    ``fraction`` times their ground-truth distance. Only images where both are labelled and
    that true distance exceeds ``min_distance`` pixels are scored (a pair that truly overlaps,
    a side view's two knees, is not an error). A tree model is prone to it: nothing in the tree
    says that the left and the right leg are two legs, so both may take the same strong
    evidence.

    Args:
        pred: ``(N, J, 2)`` predicted joints ``(x, y)``; a non-finite prediction never counts.
        gt: ``(N, J, 2)`` ground-truth joints ``(x, y)``; ``nan`` marks an unlabelled joint.
        pairs: ``{name: (a, b)}`` keypoint index pairs, e.g. from :func:`mirror_pairs`.
        labelled: optional ``(N, J)`` bool, False for unlabelled ground-truth joints.
        fraction: the share of the true distance under which the pair counts as one place.
        min_distance: pixels the true joints must lie apart for the pair to be scored.

    Returns:
        ``counted`` and ``valid``, both ``(N, P)`` bool in the order of ``pairs``; the share of
        double-counted images per pair is ``counted.sum(0) / valid.sum(0)`` (summarize with
        :func:`summarize_pck`, which pools the same way).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import double_counting
        >>> gt = np.array([[[0.0, 0.0], [40.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]]])  # 40 px apart, then 10
        >>> pred = np.array([[[19.0, 0.0], [21.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])  # both on one spot
        >>> counted, valid = double_counting(pred, gt, {"feet": (0, 1)})
        >>> counted.tolist(), valid.tolist()  # the second image's true feet are too close to score
        ([[True], [False]], [[True], [False]])
    """
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    if not min_distance >= 0:
        raise ValueError(f"min_distance must be non-negative, got {min_distance}")
    pred, gt, known = _poses(pred, gt, labelled)
    index = np.array(list(pairs.values()), dtype=np.int64).reshape(-1, 2)
    if index.size and (index.min() < 0 or index.max() >= gt.shape[1]):
        raise ValueError(f"pairs {pairs} name keypoints outside 0..{gt.shape[1] - 1}")
    a, b = index[:, 0], index[:, 1]
    with np.errstate(invalid="ignore"):
        true_distance = np.linalg.norm(gt[:, a] - gt[:, b], axis=-1)  # (N, P)
        valid = known[:, a] & known[:, b] & (true_distance > min_distance)
        counted = np.linalg.norm(pred[:, a] - pred[:, b], axis=-1) < fraction * true_distance
    return counted & valid, valid


def summarize_double_counting(counted: ArrayLike, valid: ArrayLike, names: Sequence[str]) -> dict[str, float]:
    """Per-pair and overall share (percent) of double-counted images from :func:`double_counting`.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import summarize_double_counting
        >>> counted = np.array([[True, False], [False, False]])
        >>> valid = np.array([[True, True], [True, False]])
        >>> summarize_double_counting(counted, valid, ["ankles", "knees"])
        {'ankles': 50.0, 'knees': 0.0, 'overall': 33.333333333333336}
    """
    return _summarize(counted, valid, list(names), "P")


# -- the paper's score --------------------------------------------------------------------------------


def perplexity_score(log_probs: ArrayLike) -> dict[str, float | int]:
    """The paper's score: the mean over images of ``-log P(L_gt | I)`` (lower is better).

    Ramanan (2006) scores a model by the negative log probability of each test image's
    ground-truth pose under the model's posterior, averaged over the test set (a perplexity up
    to a log scale). A ground-truth pose the model cannot represent at all (``log_prob = -inf``:
    off the state grid, outside the pairwise bins, or an image with no supported pose) would make
    that mean infinite; such images are left out of the mean and counted separately under
    ``"num_unsupported"``, so the mean alone flatters a model that rules out many true poses:
    always report both.

    Args:
        log_probs: ``(N,)`` natural-log ``log P(L_gt | I)`` per image, e.g. from
            ``PoseDistribution.log_prob``; ``-inf`` marks an unsupported ground truth.

    Returns:
        ``{"mean_neg_log_prob": float, "num_images": N, "num_scored": int,
        "num_unsupported": int}``; the mean is over the scored (finite) images, ``nan`` when
        there are none.

    Raises:
        ValueError: for a shape other than ``(N,)``, or ``nan`` / ``+inf`` values (not an
            unsupported pose: ``PoseDistribution.log_prob`` gives ``-inf`` for those, and for an
            image where no pose at all is supported).

    Examples:
        >>> import torch
        >>> from torchparse.evaluation.metrics import perplexity_score
        >>> perplexity_score(torch.tensor([-1.0, -3.0, float("-inf")]))  # the third pose is unsupported
        {'mean_neg_log_prob': 2.0, 'num_images': 3, 'num_scored': 2, 'num_unsupported': 1}
    """
    lp = _as_float(log_probs, "log_probs")
    if lp.ndim != 1:
        raise ValueError(f"log_probs must have shape (N,), got {lp.shape}")
    if bool(np.isnan(lp).any()) or bool((lp == np.inf).any()):
        raise ValueError(
            "log_probs contain nan or +inf; only -inf (unsupported pose) is allowed; a log-probability "
            "computed as score - log Z by hand gives nan on an image with no supported pose: map those to -inf"
        )
    finite = np.isfinite(lp)
    scored = int(finite.sum())
    unsupported = len(lp) - scored
    if unsupported:
        logger.info("%d of %d ground-truth poses are unsupported (log_prob = -inf)", unsupported, len(lp))
    if bool((lp[finite] > 1e-6).any()):
        logger.warning("some log_probs are positive (up to %.3g): not log probabilities?", float(lp[finite].max()))
    mean = float(-lp[finite].mean()) if scored else math.nan
    return {"mean_neg_log_prob": mean, "num_images": len(lp), "num_scored": scored, "num_unsupported": unsupported}


# -- several people per image: detection and the pose of each person found ----------------------------


def _boxes(x: ArrayLike, what: str) -> np.ndarray:
    boxes = _as_float(x, what)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"{what} must have shape (N, 4) holding (x0, y0, x1, y1), got {boxes.shape}")
    with np.errstate(invalid="ignore"):
        flipped = (boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])
    if bool(flipped.any()):
        raise ValueError(f"{what} must have x0 <= x1 and y0 <= y1, not so in rows {np.flatnonzero(flipped).tolist()}")
    return boxes


def box_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """The intersection over union of every box of ``a`` with every box of ``b``.

    Args:
        a: ``(N, 4)`` boxes ``(x0, y0, x1, y1)``.
        b: ``(M, 4)`` boxes.

    Returns:
        ``(N, M)`` float64 IoU in ``[0, 1]``; 0 where the union is empty (two empty boxes), and
        ``nan`` wherever a box has a ``nan`` coordinate.

    Convention:
        Boxes are continuous: a box's area is ``(x1 - x0) * (y1 - y0)``, no pixel added (boxes
        from :func:`torchparse.data.joint_boxes` run over the pixel edges of the people).

    Examples:
        >>> from torchparse.evaluation.metrics import box_iou
        >>> box_iou([[0, 0, 2, 2]], [[1, 0, 3, 2], [5, 5, 6, 6]]).tolist()  # overlap 2 of union 6
        [[0.3333333333333333, 0.0]]
    """
    a, b = _boxes(a, "a"), _boxes(b, "b")
    across = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    down = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(across, 0, None) * np.clip(down, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), np.where(np.isnan(union), np.nan, 0.0))


def _scores(x: ArrayLike, length: int) -> np.ndarray:
    scores = _as_float(x, "scores")
    if scores.shape != (length,):
        raise ValueError(f"scores must have shape (D,) = ({length},), one per detection, got {scores.shape}")
    if bool(np.isnan(scores).any()):
        raise ValueError("scores contain nan: every detection needs a comparable score")
    return scores


def match_detections(
    pred_boxes: ArrayLike, scores: ArrayLike, true_boxes: ArrayLike, iou_threshold: float = 0.5
) -> np.ndarray:
    """Detections of one image matched to its true people, greedily by score.

    Detections are taken by decreasing score (equal scores in their given order); each is matched
    to the not yet matched true person its box overlaps most (box IoU, :func:`box_iou`; equal
    IoUs: the lower index), if that IoU is at least ``iou_threshold``; otherwise it is a false
    detection. A true person is matched once at most, so a second detection of a person is a
    false one. Because the order is by score, the matches of the detections scoring at least any
    ``t`` are those that matching them alone would give: one matching serves every threshold.

    The match is on boxes only, not on the pose: whether a detection found a person is kept apart
    from how well it parsed it (strict PCP of the matched people, :func:`score_crowds`).

    Args:
        pred_boxes: ``(D, 4)`` the detections' boxes ``(x0, y0, x1, y1)``.
        scores: ``(D,)`` their scores, higher is more confident (no ``nan``).
        true_boxes: ``(P, 4)`` the true people's boxes.
        iou_threshold: the least IoU of a match, in ``(0, 1]``.

    Returns:
        ``(D,)`` int64: the index of the true person each detection is matched to, or -1.

    Examples:
        >>> from torchparse.evaluation.metrics import match_detections
        >>> truth = [[0, 0, 10, 10], [20, 0, 30, 10]]
        >>> found = [[0, 0, 10, 9], [1, 0, 10, 10], [20, 0, 29, 10]]  # two on person 0, one on 1
        >>> match_detections(found, [0.5, 0.9, 0.2], truth).tolist()  # the higher score wins person 0
        [-1, 0, 1]
    """
    if not 0 < iou_threshold <= 1:
        raise ValueError(f"iou_threshold must lie in (0, 1], got {iou_threshold}")
    pred_boxes, true_boxes = _boxes(pred_boxes, "pred_boxes"), _boxes(true_boxes, "true_boxes")
    scores = _scores(scores, len(pred_boxes))
    iou = np.nan_to_num(box_iou(pred_boxes, true_boxes), nan=-1.0)
    matched = np.full(len(pred_boxes), -1, dtype=np.int64)
    free = np.ones(len(true_boxes), dtype=bool)
    for d in np.argsort(-scores, kind="stable"):
        if not free.any():
            break
        overlap = np.where(free, iou[d], -1.0)
        best = int(np.argmax(overlap))
        if overlap[best] >= iou_threshold:
            matched[d] = best
            free[best] = False
    return matched


def precision_recall(scores: ArrayLike, hits: ArrayLike, num_true: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The precision-recall curve of detections pooled over images, one point per distinct score.

    At threshold ``t`` the detections scoring ``>= t`` are kept: recall is their true matches
    over ``num_true`` and precision their true matches over their number. Detections of equal
    score are kept or dropped together.

    Args:
        scores: ``(D,)`` every detection's score (no ``nan``).
        hits: ``(D,)`` bool, True for a detection matched to a true person
            (:func:`match_detections` ``>= 0``).
        num_true: the number of true people, ``>= 0``.

    Returns:
        ``thresholds``, ``precision`` and ``recall``, each ``(m,)`` float64 over the ``m``
        distinct scores, the thresholds decreasing (so recall never decreases); recall is
        ``nan`` when ``num_true`` is 0. Empty arrays without detections.

    Examples:
        >>> from torchparse.evaluation.metrics import precision_recall
        >>> t, p, r = precision_recall([0.9, 0.8, 0.8, 0.1], [True, False, True, True], num_true=4)
        >>> t.tolist(), p.tolist(), r.tolist()  # the two 0.8 detections enter together
        ([0.9, 0.8, 0.1], [1.0, 0.6666666666666666, 0.75], [0.25, 0.5, 0.75])
    """
    hits = _as_bool(hits, "hits")
    if hits.ndim != 1:
        raise ValueError(f"hits must have shape (D,), got {hits.shape}")
    scores = _scores(scores, len(hits))
    if int(num_true) != num_true or num_true < 0:
        raise ValueError(f"num_true must be a non-negative integer, got {num_true}")
    order = np.argsort(-scores, kind="stable")
    scores, hits = scores[order], hits[order]
    true_positives = np.cumsum(hits)
    kept = np.arange(1, len(hits) + 1)
    last = np.r_[scores[1:] != scores[:-1], True] if len(hits) else np.zeros(0, bool)  # each score's last
    tp, n = true_positives[last].astype(np.float64), kept[last].astype(np.float64)
    recall = tp / num_true if num_true else np.full(len(tp), np.nan)
    return scores[last], tp / n, recall


def average_precision(scores: ArrayLike, hits: ArrayLike, num_true: int) -> float:
    """The area under the precision-recall curve of :func:`precision_recall`, precision made
    monotone: at each recall the best precision at that recall or beyond (the all-point
    interpolated average precision of PASCAL VOC 2010 on).

    ``AP = sum_k (r_k - r_{k-1}) max_{j >= k} p_j`` over the curve's points, ``r_0 = 0``. Recall
    that no threshold reaches adds nothing, so missed people lower it.

    Returns:
        AP in ``[0, 1]``; 0 without detections, ``nan`` when ``num_true`` is 0.

    Examples:
        >>> from torchparse.evaluation.metrics import average_precision
        >>> # points (recall, precision): (1/4, 1), (2/4, 2/3), (3/4, 3/4); the 2/3 is raised to 3/4
        >>> average_precision([0.9, 0.8, 0.8, 0.1], [True, False, True, True], num_true=4)
        0.625
    """
    _, precision, recall = precision_recall(scores, hits, num_true)
    if not num_true:
        return math.nan
    if not len(recall):
        return 0.0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * envelope))


@dataclass
class Detections:
    """What a detector gives for one image: ``D`` people, each a box, a score and (for the pose
    scores) its joints.

    Attributes:
        boxes: ``(D, 4)`` ``(x0, y0, x1, y1)`` in the image's pixels.
        scores: ``(D,)`` higher is more confident.
        joints: ``(D, J, 2)`` ``(x, y)`` each detection's pose, or ``None`` (no pose scores).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import Detections
        >>> Detections(np.zeros((0, 4)), np.zeros(0)).boxes.shape  # nothing found
        (0, 4)
    """

    boxes: ArrayLike
    scores: ArrayLike
    joints: ArrayLike | None = None


def matched_pcp(
    pred_joints: ArrayLike,
    matched: ArrayLike,
    true_joints: ArrayLike,
    labelled: ArrayLike | None = None,
    sticks: Sequence[Stick] = PARSE_STICKS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strict PCP of every true person of one image, by the detection matched to it.

    Args:
        pred_joints: ``(D, J, 2)`` the detections' joints ``(x, y)``.
        matched: ``(D,)`` int, each detection's true person or -1 (:func:`match_detections`).
        true_joints: ``(P, J, 2)`` the true people's joints; ``nan`` marks an unlabelled one.
        labelled: optional ``(P, J)`` bool, False for unlabelled true joints.
        sticks: the ``S`` sticks (default: the ten PARSE / LSP sticks).

    Returns:
        ``correct`` and ``valid``, both ``(P, S)`` bool as from :func:`strict_pcp`, and
        ``found`` ``(P,)`` bool. A true person no detection matched has all its sticks wrong
        (``correct`` False, ``valid`` as labelled): missing a person costs its sticks.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.metrics import matched_pcp
        >>> truth = np.arange(56.0).reshape(2, 14, 2) * 10  # two people
        >>> correct, valid, found = matched_pcp(truth[1:], [1], truth)  # one detection, on person 1
        >>> correct.sum(1).tolist(), valid.sum(1).tolist(), found.tolist()
        ([0, 10], [10, 10], [False, True])
    """
    truth = _as_float(true_joints, "true_joints")
    if truth.ndim != 3 or truth.shape[-1] != 2:
        raise ValueError(f"true_joints must have shape (P, J, 2) holding (x, y), got {truth.shape}")
    pred = _as_float(pred_joints, "pred_joints")
    if pred.ndim != 3 or pred.shape[1:] != truth.shape[1:]:
        raise ValueError(f"pred_joints must have shape (D, {truth.shape[1]}, 2), got {pred.shape}")
    matched = np.asarray(matched)
    if matched.shape != (len(pred),) or not np.issubdtype(matched.dtype, np.integer):
        raise ValueError(f"matched must be an integer array of shape (D,) = ({len(pred)},), got {matched.shape}")
    people = matched[matched >= 0]
    if bool((matched < -1).any()) or bool((people >= len(truth)).any()) or len(set(people.tolist())) != len(people):
        raise ValueError(f"matched must hold distinct true people in 0..{len(truth) - 1} or -1, got {matched.tolist()}")
    posed = np.full(truth.shape, np.nan)
    posed[people] = pred[matched >= 0]
    found = np.zeros(len(truth), dtype=bool)
    found[people] = True
    correct, valid = strict_pcp(posed, truth, sticks, labelled)
    return correct, valid, found


def score_crowds(
    truths: Sequence,
    detections: Sequence[Detections],
    iou_threshold: float = 0.5,
    score_threshold: float = -math.inf,
    sticks: Sequence[Stick] = PARSE_STICKS,
) -> dict[str, dict[str, float]]:
    """Detection and pose scores of images of several people, per number of people per image.

    In each image the detections are matched to the true people by :func:`match_detections`.
    Recall, precision and strict PCP count the detections scoring at least ``score_threshold``;
    average precision runs over every threshold. The images are grouped by their number of true
    people; each group's figures pool its images' people and detections.

    Args:
        truths: per image, the true people: anything with ``boxes`` ``(P, 4)``, ``joints``
            ``(P, J, 2)`` and ``labelled`` ``(P, J)`` (a :class:`torchparse.data.Crowd`).
        detections: per image, its :class:`Detections` (``joints`` needed for the PCP figures).
        iou_threshold: the least box IoU of a match.
        score_threshold: the detections kept for recall, precision and PCP.
        sticks: the sticks of strict PCP.

    Returns:
        ``{group: figures}``, the groups ``"1"``, ``"2"``, ... (people per image) and ``"all"``;
        each group's figures: ``images``, ``people`` and ``detections`` (counts, the detections
        kept), ``recall`` (% of the people matched), ``precision`` (% of the detections kept
        matched, ``nan`` with none kept), ``ap`` (:func:`average_precision` in %), ``pcp`` (strict
        PCP % over every valid stick of every true person, a missed person's sticks wrong) and
        ``pcp_found`` (the same over the people found only; ``nan`` with none found); both PCP
        figures are ``nan`` when some detection has no joints.

    Raises:
        ValueError: for a different number of truths and detections, or inconsistent shapes.

    Examples:
        >>> import numpy as np
        >>> from torchparse.data import joint_boxes
        >>> from torchparse.evaluation.metrics import Detections, score_crowds
        >>> class Truth:  # one image of two people, the second 100 pixels right of the first
        ...     joints = np.stack([np.arange(28.0).reshape(14, 2), np.arange(28.0).reshape(14, 2) + [100, 0]])
        ...     labelled = np.ones((2, 14), bool)
        ...     boxes = joint_boxes(joints)
        >>> found = Detections(Truth.boxes[:1], [1.0], Truth.joints[:1])  # the first person found, exactly
        >>> figures = score_crowds([Truth], [found])["2"]
        >>> figures["recall"], figures["precision"], figures["ap"], figures["pcp"], figures["pcp_found"]
        (50.0, 100.0, 50.0, 50.0, 100.0)
    """
    if len(truths) != len(detections):
        raise ValueError(f"need one Detections per image: {len(truths)} truths, {len(detections)} detections")
    if math.isnan(score_threshold):
        raise ValueError("score_threshold must not be nan")
    per_image = []
    for i, (truth, found) in enumerate(zip(truths, detections, strict=True)):
        if not isinstance(found, Detections):
            raise TypeError(f"detections[{i}] must be a Detections, got {type(found).__name__}")
        true_boxes = _boxes(truth.boxes, f"truths[{i}].boxes")
        true_joints = _as_float(truth.joints, f"truths[{i}].joints")
        if true_joints.ndim != 3 or len(true_joints) != len(true_boxes):
            raise ValueError(
                f"truths[{i}] must have joints (P, J, 2) for its {len(true_boxes)} boxes, got {true_joints.shape}"
            )
        boxes = _boxes(found.boxes, f"detections[{i}].boxes")
        scores = _scores(found.scores, len(boxes))
        matched = match_detections(boxes, scores, true_boxes, iou_threshold)
        kept = scores >= score_threshold
        entry = {"people": len(true_boxes), "scores": scores, "hits": matched >= 0, "kept": kept}
        if found.joints is None:
            entry["pcp"] = None
        else:
            joints = _as_float(found.joints, f"detections[{i}].joints")
            if joints.shape[0] != len(boxes):
                raise ValueError(f"detections[{i}] has {len(boxes)} boxes but {joints.shape[0]} poses")
            entry["pcp"] = matched_pcp(joints, np.where(kept, matched, -1), true_joints, truth.labelled, sticks)
        per_image.append(entry)
    groups = sorted({e["people"] for e in per_image})
    out = {str(n): _crowd_figures([e for e in per_image if e["people"] == n]) for n in groups}
    out["all"] = _crowd_figures(per_image)
    return out


def _crowd_figures(entries: list[dict]) -> dict[str, float]:
    people = sum(e["people"] for e in entries)
    scores = np.concatenate([e["scores"] for e in entries]) if entries else np.zeros(0)
    hits = np.concatenate([e["hits"] for e in entries]) if entries else np.zeros(0, bool)
    kept = np.concatenate([e["kept"] for e in entries]) if entries else np.zeros(0, bool)
    matched_kept = int((hits & kept).sum())
    figures = {
        "images": float(len(entries)),
        "people": float(people),
        "detections": float(kept.sum()),
        "recall": 100.0 * matched_kept / people if people else math.nan,
        "precision": 100.0 * matched_kept / int(kept.sum()) if kept.any() else math.nan,
        "ap": 100.0 * average_precision(scores, hits, people),
        "pcp": math.nan,
        "pcp_found": math.nan,
    }
    if entries and all(e["pcp"] is not None for e in entries):
        correct = np.concatenate([e["pcp"][0] for e in entries])
        valid = np.concatenate([e["pcp"][1] for e in entries])
        found = np.concatenate([e["pcp"][2] for e in entries])
        if valid.any():
            figures["pcp"] = 100.0 * float(correct.sum()) / float(valid.sum())
        if valid[found].any():
            figures["pcp_found"] = 100.0 * float(correct[found].sum()) / float(valid[found].sum())
    return figures
