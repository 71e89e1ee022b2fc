"""Pose-estimation scores: strict PCP over sticks, PCK, and the paper's perplexity-style score.

Poses are ``(x, y)`` keypoints in pixels, in any consistent coordinate frame (prediction and
ground truth in the same one). Every function takes NumPy arrays or torch tensors (moved to the
CPU and read as float64) and returns NumPy arrays or plain Python numbers.

Each per-item score comes back as two boolean arrays of the same shape, ``correct`` and
``valid``: ``valid`` says whether the item could be scored at all (its ground truth is labelled)
and ``correct`` is False wherever ``valid`` is. Percentages are then ``correct.sum() / valid.sum()``
over whatever the caller groups by; :func:`summarize_pcp` and :func:`summarize_pck` do that per
stick / joint and overall.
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
    "Stick",
    "double_counting",
    "limb_end_pairs",
    "mirror_pairs",
    "pck",
    "perplexity_score",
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
