"""Confidence a user can check: each part's probability that its stick is right by strict PCP,
each person's that most of the pose is, from exact samples of the posterior, and a calibration
map fitted on validation parses that makes those probabilities match the observed frequencies.

What the probabilities promise:

- a part's confidence is ``P(stick s is correct by strict PCP | I)``: the probability, under the
  posterior P(L | I), that both ends of the stick the parse reports lie within half the stick's
  length of where the true pose puts them;
- a person's confidence is ``P(at least 80 % of the sticks are correct | I)`` under the same
  posterior (8 of the 10 human sticks).

Both are expectations over the unknown true pose, estimated from ``n`` exact samples
``L^(1..n) ~ P(L | I)``: each sample is treated as the true pose and the reported pose is scored
against it by :func:`~torchparse.evaluation.metrics.strict_pcp`, so the half-length radius is the
sample's own stick length (what strict PCP uses, the true length in the world that sample
describes) and the stick ends are the means of the part ends, exactly as the metric reads them.
Marginals alone cannot give this: an end shared by two parts (a knee is the mean of the upper
leg's far end and the lower leg's anchor) and the torso's shoulder and hip midpoints depend on
several parts jointly, and the person's count of correct sticks on all of them. The Monte Carlo
error of a part's estimate is at most ``0.5 / sqrt(n)`` (0.035 at the default 200 samples).

The model's own probabilities are those of a model that is wrong in known ways (parts of fixed
length, a pose prior fitted to training images), so a :class:`Calibration` first sets the
temperature of the CRF's energy the samples are drawn at
(:meth:`~torchparse.PoseDistribution.tempered`: one number for the whole posterior, which keeps
the dependence between the parts that the person's probability needs), then maps each stick's
probability through a monotone logistic curve (Platt scaling) fitted on validation parses, and
the person's likewise; it also holds the threshold of the ``low_confidence`` flag. A calibration
belongs to one model: it records the SHA-256 of the weights file it was fitted for, and
:func:`load_calibration` refuses it for other weights. ``bench/calibrate.py`` fits one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..core.distribution import PoseDistribution
from ..core.part_tree import PartTree
from ..parsing.result import ParseResult
from .metrics import PARSE_STICKS, ArrayLike, Stick, sticks_from_part_tree, strict_pcp

__all__ = [
    "PERSON_FRACTION",
    "Calibration",
    "PCPConfidence",
    "PlattMap",
    "calibration_path",
    "calibration_report",
    "expected_calibration_error",
    "file_digest",
    "load_calibration",
    "pcp_confidence",
    "posterior_pcp_confidence",
    "reliability",
    "sticks_of",
]

logger = logging.getLogger(__name__)

PERSON_FRACTION = 0.8
"""The share of sticks that must be correct for a person's pose to count as right."""

_EPS = 0.0025  # confidences are clipped into [_EPS, 1 - _EPS] before their logit (half a sample of 200)


def sticks_of(tree: PartTree) -> tuple[Stick, ...]:
    """The sticks strict PCP scores for ``tree``, one per part in its order:
    :data:`~torchparse.evaluation.metrics.PARSE_STICKS` for the 10-part human over the 14 PARSE /
    LSP keypoints (its torso from the shoulder midpoint), else
    :func:`~torchparse.evaluation.metrics.sticks_from_part_tree`.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.evaluation.calibration import sticks_of
        >>> from torchparse.testing import toy_tree
        >>> [s.name for s in sticks_of(tp.PartTree.human10())][:3], [s.name for s in sticks_of(toy_tree())]
        (['torso', 'head', 'left_upper_arm'], ['body', 'tail'])
    """
    human = PartTree.human10()
    if tuple(tree.keypoints) == tuple(human.keypoints) and tuple(tree.names) == tuple(s.name for s in PARSE_STICKS):
        return PARSE_STICKS
    return sticks_from_part_tree(tree)


@dataclass(frozen=True)
class PCPConfidence:
    """Probabilities of correctness of the sticks of a batch of ``B`` parses.

    Attributes:
        parts: ``(B, S)`` float64, ``P(stick s correct by strict PCP | I)``.
        person: ``(B,)`` float64, ``P(at least `fraction` of the S sticks correct | I)``.
        fraction: the share of sticks that counts a person's pose as right.
        num_samples: the posterior samples the estimates are means over (0: not estimated from
            samples, e.g. after a calibration map).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.calibration import PCPConfidence
        >>> c = PCPConfidence(np.array([[0.9, 0.2]]), np.array([0.1]), 0.8, 100)
        >>> c.expected.tolist()  # the expected share of correct sticks
        [0.55]
    """

    parts: np.ndarray
    person: np.ndarray
    fraction: float = PERSON_FRACTION
    num_samples: int = 0

    @property
    def expected(self) -> np.ndarray:
        """``(B,)`` the expected share of correct sticks: the mean of :attr:`parts`."""
        return self.parts.mean(1)


def _needed(fraction: float, num_sticks: int) -> int:
    """The fewest correct sticks that make ``fraction`` of ``num_sticks`` (8 of 10 at 0.8)."""
    return math.ceil(fraction * num_sticks - 1e-9)


def pcp_confidence(
    predicted: ArrayLike,
    sample_joints: ArrayLike,
    sticks: Sequence[Stick] = PARSE_STICKS,
    fraction: float = PERSON_FRACTION,
) -> PCPConfidence:
    """Monte Carlo estimates of each stick's and each person's probability of being right.

    Each sample is scored as the true pose: ``parts[b, s]`` is the share of samples ``n`` under
    which stick ``s`` of ``predicted[b]`` is correct by strict PCP (both ends within half the
    sample's stick length of the sample's ends), ``person[b]`` the share under which at least
    ``ceil(fraction * S)`` sticks are.

    Args:
        predicted: ``(B, J, 2)`` the reported keypoints ``(x, y)`` (e.g. the MAP pose's).
        sample_joints: ``(n, B, J, 2)`` the keypoints of ``n`` exact samples of P(L | I) in the
            same pixels (e.g. :attr:`~torchparse.ParseResult.sample_joints`).
        sticks: the ``S`` sticks scored (:func:`sticks_of` the model's tree).
        fraction: the share of sticks that must be right for the person, in ``(0, 1]``.

    Returns:
        A :class:`PCPConfidence`.

    Raises:
        ValueError: for shapes that do not match, no samples or a ``fraction`` outside ``(0, 1]``.

    Convention:
        Keypoints are ``(x, y)`` pixels, prediction and samples in the same frame.

    Examples:
        Four samples of a two-stick toy: the prediction matches two of them exactly, one moves
        the tail's far end ``c`` away, one the whole pose:

        >>> import numpy as np
        >>> from torchparse.evaluation.calibration import pcp_confidence, sticks_of
        >>> from torchparse.testing import toy_tree
        >>> pose = np.array([[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]])  # (B, J, 2): keypoints a, b, c
        >>> samples = np.stack([pose, pose, pose + [[0, 0], [0, 0], [9, 0]], pose + 40])  # (n, B, J, 2)
        >>> c = pcp_confidence(pose, samples, sticks_of(toy_tree()), fraction=1.0)
        >>> c.parts.tolist(), c.person.tolist()  # body right in 3 of 4, tail in 2 of 4; both in 2 of 4
        ([[0.75, 0.5]], [0.5])
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    pred = np.asarray(predicted.cpu() if isinstance(predicted, torch.Tensor) else predicted, dtype=np.float64)
    drawn = np.asarray(
        sample_joints.cpu() if isinstance(sample_joints, torch.Tensor) else sample_joints, dtype=np.float64
    )
    if pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"predicted must be (B, J, 2) keypoints, got shape {pred.shape}")
    if drawn.ndim != 4 or drawn.shape[1:] != pred.shape:
        raise ValueError(
            f"sample_joints must be (n, B, J, 2) = (n, {', '.join(map(str, pred.shape))}), got {drawn.shape}"
        )
    n = drawn.shape[0]
    if n == 0:
        raise ValueError("sample_joints holds no samples (n = 0)")
    flat_pred = np.broadcast_to(pred, drawn.shape).reshape(-1, *pred.shape[1:])
    correct, _ = strict_pcp(flat_pred, drawn.reshape(-1, *pred.shape[1:]), sticks)
    correct = correct.reshape(n, pred.shape[0], len(sticks))
    person = (correct.sum(2) >= _needed(fraction, len(sticks))).mean(0)
    return PCPConfidence(correct.mean(0), person, fraction, n)


def posterior_pcp_confidence(
    result: ParseResult,
    num_samples: int = 200,
    generator: torch.Generator | None = None,
    fraction: float = PERSON_FRACTION,
    sticks: Sequence[Stick] | None = None,
    temperature: float = 1.0,
) -> PCPConfidence:
    """:func:`pcp_confidence` of a parse's reported joints :attr:`~torchparse.ParseResult.joints`
    under its own posterior: the result's first ``num_samples`` samples when it holds that many
    (a :class:`~torchparse.ScaleParse` draws them over scales), else as many drawn afresh from its
    distribution; with a ``temperature`` other than 1, drawn afresh from the tempered posterior
    (:meth:`~torchparse.PoseDistribution.tempered`).

    Args:
        result: a parse (one iteration of :class:`~torchparse.IterativeParser`, or a scale search's).
        num_samples: how many exact samples the estimates average, ``>= 1``.
        generator: the random generator of fresh samples.
        fraction: the share of sticks that must be right for the person.
        sticks: the sticks scored (default: :func:`sticks_of` the result's model's tree).
        temperature: the temperature of the CRF's energy the samples are drawn at.

    Returns:
        A :class:`PCPConfidence` of ``B`` parses.

    Raises:
        ValueError: for ``num_samples < 1``, a result that holds too few samples and no
            distribution to draw more from, or a temperature other than 1 for a distribution
            that cannot be tempered (a scale search's mixture).

    Examples:
        >>> import torch
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.evaluation.calibration import posterior_pcp_confidence
        >>> from torchparse.testing import toy_parser
        >>> parser = toy_parser()
        >>> images = [e.image for e in SyntheticFigures(2, image_size=(24, 20), part_tree=parser.edge_model.tree)]
        >>> final = parser(images)[-1]
        >>> c = posterior_pcp_confidence(final, 50, torch.Generator().manual_seed(0))
        >>> c.parts.shape, c.person.shape, c.num_samples, bool(((c.parts >= 0) & (c.parts <= 1)).all())
        ((2, 2), (2,), 50, True)
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    own = result.samples is not None and result.samples.shape[0] >= num_samples and result.sample_joints is not None
    if own and temperature == 1:
        drawn = result.sample_joints[:num_samples]
    elif result.distribution is not None and result.model is not None:
        distribution = result.distribution
        if temperature != 1:
            if not isinstance(distribution, PoseDistribution):
                raise ValueError(f"a {type(distribution).__name__} cannot be tempered: pass temperature=1")
            distribution = distribution.tempered(temperature)
        poses = distribution.sample(num_samples, generator)  # (n, B, K, 3)
        joints = result.model.decode(poses.flatten(0, 1))
        drawn = joints.reshape(num_samples, poses.shape[1], *joints.shape[1:])
    else:
        held = 0 if result.samples is None else result.samples.shape[0]
        raise ValueError(f"the result holds {held} samples, not {num_samples}, and no distribution to draw them from")
    if sticks is None:
        tree = result.model.tree if result.model is not None else None
        if tree is None:
            raise ValueError("the result has no model: pass its sticks")
        sticks = sticks_of(tree)
    return pcp_confidence(result.joints, drawn, sticks, fraction)


# -- reliability ------------------------------------------------------------------------------------


def _flat(confidence: ArrayLike, correct: ArrayLike, valid: ArrayLike | None) -> tuple[np.ndarray, np.ndarray]:
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    hit = np.asarray(correct).reshape(-1)
    if hit.shape != conf.shape:
        raise ValueError(f"confidence and correct must have the same shape, got {conf.shape} and {hit.shape}")
    if not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
        raise ValueError("confidence must hold probabilities in [0, 1]")
    if valid is not None:
        keep = np.asarray(valid, dtype=bool).reshape(-1)
        if keep.shape != conf.shape:
            raise ValueError(f"valid must have the shape of confidence {conf.shape}, got {keep.shape}")
        conf, hit = conf[keep], hit[keep]
    return conf, hit.astype(np.float64)


def reliability(
    confidence: ArrayLike, correct: ArrayLike, valid: ArrayLike | None = None, bins: int = 10
) -> dict[str, np.ndarray]:
    """The reliability table of predicted probabilities against outcomes, in ``bins`` equal-width
    bins of ``[0, 1]`` (1.0 falls in the last).

    Args:
        confidence: predicted probabilities, any shape.
        correct: the outcomes (bool or 0/1), the same shape.
        valid: optional bool mask of the items to count (e.g. ``strict_pcp``'s ``valid``).
        bins: the number of bins, ``>= 1``.

    Returns:
        ``{"count": (bins,), "confidence": (bins,), "accuracy": (bins,)}``: items per bin, their
        mean predicted probability and their observed frequency (``nan`` in an empty bin).

    Examples:
        >>> from torchparse.evaluation.calibration import reliability
        >>> table = reliability([0.05, 0.15, 0.9, 0.95], [False, True, True, True], bins=2)
        >>> table["count"].tolist(), table["confidence"].round(3).tolist(), table["accuracy"].tolist()
        ([2, 2], [0.1, 0.925], [0.5, 1.0])
    """
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ValueError(f"bins must be a positive int, got {bins!r}")
    conf, hit = _flat(confidence, correct, valid)
    index = np.minimum((conf * bins).astype(np.int64), bins - 1)
    count = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(index, conf, bins) / count
        accuracy = np.bincount(index, hit, bins) / count
    return {"count": count, "confidence": mean_conf, "accuracy": accuracy}


def expected_calibration_error(
    confidence: ArrayLike, correct: ArrayLike, valid: ArrayLike | None = None, bins: int = 10
) -> float:
    """Expected calibration error: ``sum_b (n_b / N) |accuracy_b - confidence_b|`` over the
    equal-width bins of :func:`reliability` (0 for a perfectly calibrated predictor; ``nan``
    for no items).

    Examples:
        >>> from torchparse.evaluation.calibration import expected_calibration_error
        >>> round(expected_calibration_error([0.05, 0.15, 0.9, 0.95], [False, True, True, True], bins=2), 4)
        0.2375
        >>> expected_calibration_error([0.5, 0.5], [True, False], bins=10)
        0.0
    """
    table = reliability(confidence, correct, valid, bins)
    total = table["count"].sum()
    if total == 0:
        return float("nan")
    used = table["count"] > 0
    gaps = np.abs(table["accuracy"][used] - table["confidence"][used])
    return float((table["count"][used] * gaps).sum() / total)


def calibration_report(
    confidence: PCPConfidence,
    correct: ArrayLike,
    valid: ArrayLike,
    calibration: Calibration,
    names: Sequence[str],
    bins: int = 10,
) -> dict:
    """How well ``confidence`` of ``B`` parses matches what happened: the expected calibration
    error of the sticks (pooled and per stick) and of the person's probability, and the precision
    and recall of ``calibration``'s flag (:meth:`Calibration.flag` of ``confidence``) at finding
    the parses with fewer than half their labelled sticks right.

    Args:
        confidence: the probabilities to check (raw, or already calibrated).
        correct: ``(B, S)`` bool, the sticks right by
            :func:`~torchparse.evaluation.metrics.strict_pcp` of the parses against the truth.
        valid: ``(B, S)`` bool, the sticks it scored (both ends labelled).
        calibration: its flag threshold and person fraction are read (its maps are not applied).
        names: the ``S`` stick names.
        bins: bins of :func:`expected_calibration_error`.

    Returns:
        ``images``, ``sticks`` (labelled), ``part_ece``, ``per_part_ece`` (by name),
        ``person_ece``, ``person_correct`` ``(B,)`` (at least ``fraction`` of the labelled sticks
        right), ``flagged``, ``bad`` (fewer than half right), ``flag_precision`` and
        ``flag_recall`` (``nan`` where nothing is flagged, or nothing is bad).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.calibration import Calibration, PCPConfidence, calibration_report
        >>> conf = PCPConfidence(np.array([[0.9, 0.8], [0.1, 0.2]]), np.array([0.7, 0.05]))
        >>> correct = np.array([[True, True], [False, True]])
        >>> cal = Calibration.identity(["a", "b"], flag_threshold=0.5)
        >>> found = calibration_report(conf, correct, np.ones((2, 2), bool), cal, ["a", "b"])
        >>> found["flagged"], found["bad"], found["flag_precision"], round(found["part_ece"], 3)
        (1, 0, 0.0, 0.3)
    """
    correct, valid = np.asarray(correct, bool), np.asarray(valid, bool)
    if correct.shape != confidence.parts.shape or valid.shape != correct.shape:
        raise ValueError(
            f"correct and valid must be (B, S) = {confidence.parts.shape}, got {correct.shape} and {valid.shape}"
        )
    share = correct.sum(1) / np.maximum(valid.sum(1), 1)
    person_correct = share >= calibration.fraction - 1e-9
    bad = share < 0.5
    flagged = calibration.flag(confidence)
    hits = int((flagged & bad).sum())
    return {
        "images": len(share),
        "sticks": int(valid.sum()),
        "part_ece": expected_calibration_error(confidence.parts, correct, valid, bins),
        "per_part_ece": {
            name: expected_calibration_error(confidence.parts[:, s], correct[:, s], valid[:, s], bins)
            for s, name in enumerate(names)
        },
        "person_ece": expected_calibration_error(confidence.person, person_correct, None, bins),
        "person_correct": person_correct,
        "flagged": int(flagged.sum()),
        "bad": int(bad.sum()),
        "flag_precision": float(hits / flagged.sum()) if flagged.sum() else float("nan"),
        "flag_recall": float(hits / bad.sum()) if bad.sum() else float("nan"),
    }


# -- calibration maps -------------------------------------------------------------------------------


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return np.exp(-np.logaddexp(0, -z))


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), _EPS, 1 - _EPS)
    return np.log(p) - np.log1p(-p)


@dataclass(frozen=True)
class PlattMap:
    """A monotone map of probabilities, ``p -> sigmoid(slope * logit(p) + offset)`` (Platt scaling
    on the logit; ``slope = 1, offset = 0`` is the identity, ``slope < 1`` softens an overconfident
    model, ``offset`` shifts its base rate).

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.calibration import PlattMap
        >>> PlattMap()(np.array([0.2, 0.9])).round(6).tolist()
        [0.2, 0.9]
        >>> PlattMap(slope=0.5)(np.array([0.2, 0.5])).round(3).tolist()
        [0.333, 0.5]
    """

    slope: float = 1.0
    offset: float = 0.0

    def __call__(self, p: ArrayLike) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        return _sigmoid(self.slope * _logit(p) + self.offset).reshape(p.shape)

    @classmethod
    def fit(
        cls, confidence: ArrayLike, correct: ArrayLike, valid: ArrayLike | None = None, prior: float = 1.0
    ) -> PlattMap:
        """The map of least log-loss on ``confidence`` against ``correct``, with a Gaussian
        penalty ``prior * ((slope - 1)^2 + offset^2) / 2`` that pulls a map fitted on few items
        toward the identity (Newton's method on the convex penalised log-loss; a positive slope
        kept, so that the map stays monotone increasing).

        Examples:
            An overconfident predictor (it says 0.9 where 70 % are right, 0.1 where 30 % are):

            >>> import numpy as np
            >>> from torchparse.evaluation.calibration import PlattMap
            >>> conf = np.repeat([0.1, 0.9], 100)
            >>> hit = np.concatenate([np.arange(100) < 30, np.arange(100) < 70])
            >>> m = PlattMap.fit(conf, hit, prior=0.0)
            >>> m(np.array([0.1, 0.9])).round(3).tolist()
            [0.3, 0.7]
        """
        if prior < 0:
            raise ValueError(f"prior must be >= 0, got {prior}")
        conf, hit = _flat(confidence, correct, valid)
        if conf.size == 0:
            return cls()
        x = _logit(conf)
        identity = np.array([1.0, 0.0])

        def loss(w: np.ndarray) -> float:
            z = w[0] * x + w[1]
            return float((np.logaddexp(0, z) - hit * z).sum() + 0.5 * prior * ((w - identity) ** 2).sum())

        w = identity.copy()  # slope, offset
        for _ in range(100):
            p = _sigmoid(w[0] * x + w[1])
            gradient = np.array([((p - hit) * x).sum(), (p - hit).sum()]) + prior * (w - identity)
            s = p * (1 - p)
            hessian = np.array([[(s * x * x).sum(), (s * x).sum()], [(s * x).sum(), s.sum()]])
            step = np.linalg.solve(hessian + (prior + 1e-9) * np.eye(2), gradient)
            # damped: a full Newton step can overshoot where few items sit far out on the logit
            scale, before = 1.0, loss(w)
            while loss(w - scale * step) > before and scale > 1e-6:
                scale /= 2
            w = w - scale * step
            if np.abs(scale * step).max() < 1e-10:
                break
        if w[0] <= 0:
            logger.warning("a calibration map fitted with slope %.3g <= 0 (no signal): kept the identity", w[0])
            return cls()
        return cls(float(w[0]), float(w[1]))


def file_digest(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, as hex (what a :class:`Calibration` records of its model).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchparse.evaluation.calibration import file_digest
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     (Path(folder) / "w.pt").write_bytes(b"abc")
        ...     file_digest(Path(folder) / "w.pt")[:16]
        3
        'ba7816bf8f01cfea'
    """
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class Calibration:
    """The calibration of one model's confidences: the temperature of the CRF's energy the raw
    confidences are sampled at, a :class:`PlattMap` per stick and one for the person, and the
    threshold of the ``low_confidence`` flag.

    A parse is flagged when its calibrated expected share of correct sticks (the mean of the
    calibrated part confidences) is below ``flag_threshold``.

    Attributes:
        parts: one map per stick name.
        person: the map of the person-level probability.
        flag_threshold: the flag's threshold on the calibrated expected share of correct sticks.
        temperature: the temperature of the final posterior the raw confidences are sampled at
            (:meth:`~torchparse.PoseDistribution.tempered`; 1: the model's own).
        fraction: the share of sticks that counts a person's pose as right.
        num_samples: the posterior samples the raw confidences were estimated from when fitting.
        weights_sha256: the SHA-256 of the weights file the maps were fitted for ("" for any).
        fitted_on: free text: the images fitted on, and how.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.calibration import Calibration, PCPConfidence, PlattMap
        >>> cal = Calibration({"body": PlattMap(0.5), "tail": PlattMap()}, PlattMap(), flag_threshold=0.4)
        >>> out = cal(PCPConfidence(np.array([[0.2, 0.2], [0.9, 0.9]]), np.array([0.1, 0.8])), ["body", "tail"])
        >>> out.parts.round(3).tolist(), cal.flag(out).tolist()
        ([[0.333, 0.2], [0.75, 0.9]], [True, False])
        >>> Calibration.from_dict(cal.to_dict()) == cal
        True
    """

    parts: Mapping[str, PlattMap]
    person: PlattMap = field(default_factory=PlattMap)
    flag_threshold: float = 0.5
    temperature: float = 1.0
    fraction: float = PERSON_FRACTION
    num_samples: int = 200
    weights_sha256: str = ""
    fitted_on: str = ""

    @classmethod
    def identity(cls, names: Sequence[str], **options) -> Calibration:
        """No mapping: the model's own probabilities (``options`` set the other fields)."""
        return cls({name: PlattMap() for name in names}, PlattMap(), **options)

    def __call__(self, raw: PCPConfidence, names: Sequence[str]) -> PCPConfidence:
        """The calibrated :class:`PCPConfidence` of ``raw``, whose stick ``s`` is ``names[s]``
        (a stick without a map keeps its raw value)."""
        if len(names) != raw.parts.shape[1]:
            raise ValueError(f"{len(names)} stick names for {raw.parts.shape[1]} sticks")
        parts = np.stack(
            [self.parts.get(name, PlattMap())(raw.parts[:, s]) for s, name in enumerate(names)], 1
        ).reshape(raw.parts.shape)
        return PCPConfidence(parts, self.person(raw.person), raw.fraction, 0)

    def confidence(
        self,
        result: ParseResult,
        generator: torch.Generator | None = None,
        tempered: bool = True,
        tree: PartTree | None = None,
    ) -> PCPConfidence:
        """The calibrated confidences of a parse: :func:`posterior_pcp_confidence` of ``result``
        from :attr:`num_samples` samples (at :attr:`temperature` when ``tempered``; a scale
        search's mixture has no tempered form and uses its own samples), mapped by this
        calibration. These are the numbers of the parse command's JSON (``confidence`` per part,
        ``mean_confidence``, ``person_confidence``; ``low_confidence`` is :meth:`flag`).
        ``tree``: the part tree whose sticks are scored (default: the result's model's; a scale
        search's result has no one model and needs it).

        Examples:
            >>> import torch
            >>> from torchparse.evaluation.calibration import Calibration, sticks_of
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> image = (torch.rand(24, 20, 3) * 255).to(torch.uint8).numpy()
            >>> result = parser([image], iterations=0)[-1]
            >>> names = [s.name for s in sticks_of(parser.edge_model.tree)]
            >>> found = Calibration.identity(names, num_samples=50).confidence(result, torch.Generator().manual_seed(0))
            >>> found.parts.shape, bool(((found.parts >= 0) & (found.parts <= 1)).all())
            ((1, 2), True)
        """
        if tree is None and result.model is None:
            raise ValueError("this result has no model (a scale search's): pass its part tree as tree=")
        sticks = sticks_of(result.model.tree if tree is None else tree)
        temperature = self.temperature if tempered else 1.0
        raw = posterior_pcp_confidence(result, self.num_samples, generator, sticks=sticks, temperature=temperature)
        return self(raw, [s.name for s in sticks])

    def flag(self, calibrated: PCPConfidence) -> np.ndarray:
        """``(B,)`` bool: the parses flagged as probably wrong (expected share of correct sticks
        below :attr:`flag_threshold`)."""
        return calibrated.expected < self.flag_threshold

    def to_dict(self) -> dict:
        """Plain data (JSON-able; the inverse of :meth:`from_dict`)."""
        return {
            "format": "torchparse-calibration-1",
            "parts": {name: [m.slope, m.offset] for name, m in self.parts.items()},
            "person": [self.person.slope, self.person.offset],
            "flag_threshold": self.flag_threshold,
            "temperature": self.temperature,
            "fraction": self.fraction,
            "num_samples": self.num_samples,
            "weights_sha256": self.weights_sha256,
            "fitted_on": self.fitted_on,
            "map": "p -> sigmoid(slope * logit(p) + offset), [slope, offset]",
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> Calibration:
        """A calibration from :meth:`to_dict`'s data."""
        if data.get("format") != "torchparse-calibration-1":
            raise ValueError(f"not a torchparse calibration (format {data.get('format')!r})")
        return cls(
            {name: PlattMap(*map(float, m)) for name, m in data["parts"].items()},
            PlattMap(*map(float, data["person"])),
            float(data["flag_threshold"]),
            float(data.get("temperature", 1.0)),
            float(data["fraction"]),
            int(data["num_samples"]),
            str(data.get("weights_sha256", "")),
            str(data.get("fitted_on", "")),
        )

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON to ``path``; returns the path."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def calibration_path(weights: str | Path) -> Path:
    """Where the calibration of a weights file lives: beside it, ``NAME.calibration.json`` for
    ``NAME.pt``.

    Examples:
        >>> from torchparse.evaluation.calibration import calibration_path
        >>> calibration_path("runs/people/model.pt").as_posix()
        'runs/people/model.calibration.json'
    """
    weights = Path(weights)
    return weights.with_name(f"{weights.stem}.calibration.json")


def load_calibration(weights: str | Path) -> Calibration | None:
    """The calibration stored beside the weights file ``weights`` (:func:`calibration_path`), or
    ``None`` (logged) when there is none, or when it was fitted for other weights (its recorded
    SHA-256 differs from the file's): a map fitted on another model's parses would mislead.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchparse.evaluation.calibration import Calibration, calibration_path, file_digest, load_calibration
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     weights = Path(folder) / "model.pt"
        ...     _ = weights.write_bytes(b"weights")
        ...     missing = load_calibration(weights)
        ...     _ = Calibration.identity(["torso"], weights_sha256=file_digest(weights)).save(calibration_path(weights))
        ...     found = load_calibration(weights)
        ...     _ = weights.write_bytes(b"other weights")
        ...     stale = load_calibration(weights)
        >>> missing, list(found.parts), stale
        (None, ['torso'], None)
    """
    weights = Path(weights)
    path = calibration_path(weights)
    if not path.is_file():
        logger.info("no calibration beside %s (%s): the model's own probabilities are reported", weights, path.name)
        return None
    calibration = Calibration.from_dict(json.loads(path.read_text()))
    if calibration.weights_sha256 and weights.is_file() and calibration.weights_sha256 != file_digest(weights):
        logger.warning(
            "%s was fitted for other weights than %s: not used (refit it with bench/calibrate.py)", path, weights
        )
        return None
    return calibration
