"""Every person in an image (torchparse.parsing.people): root peaks, backtracked poses, boxes and
non-maximum suppression, on the toy model where every score can be checked."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchparse.parsing.people import box_containment, box_overlap, clashes, detect_people, suppress
from torchparse.testing import toy_model

MODEL = toy_model()  # T = 4, stride 2, the tail 6 pixels (3 cells) below the body's anchor


def two_figures(dtype=torch.float64) -> torch.Tensor:
    phi = torch.full((1, 2, 4, 10, 10), -5.0, dtype=dtype)
    phi[0, 0, 0, 1, 1] = phi[0, 1, 0, 4, 1] = 5.0
    phi[0, 0, 0, 5, 7] = phi[0, 1, 0, 8, 7] = 4.0
    return phi


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_figures_are_two_people_best_first(dtype):
    people = detect_people(MODEL.crf.distribution(two_figures(dtype)), MODEL, threshold=1.0)[0]
    assert [p.root for p in people] == [(0, 1, 1), (0, 5, 7)]
    assert [p.pose.tolist() for p in people] == [[[0, 1, 1], [0, 4, 1]], [[0, 5, 7], [0, 8, 7]]]
    assert [p.score for p in people] == pytest.approx([10.0, 8.0])
    assert people[0].box[0] < people[0].box[2] < people[1].box[0]  # side by side, apart
    assert len(detect_people(MODEL.crf.distribution(two_figures(dtype)), MODEL, max_people=1)[0]) == 1
    assert len(detect_people(MODEL.crf.distribution(two_figures(dtype)), MODEL, threshold=9.0)[0]) == 1


def test_a_figure_seen_twice_is_one_person():
    phi = two_figures()
    phi[0, 0, 0, 3, 1] = phi[0, 1, 0, 6, 1] = 4.5  # the first figure again, two cells lower
    d = MODEL.crf.distribution(phi)
    assert [p.root for p in detect_people(d, MODEL, threshold=1.0)[0]] == [(0, 1, 1), (0, 5, 7)]
    kept = detect_people(d, MODEL, threshold=1.0, overlap=1.0, containment=1.0)[0]
    assert [p.root for p in kept] == [(0, 1, 1), (0, 3, 1), (0, 5, 7)]


@pytest.mark.parametrize("seed", range(4))
def test_detections_are_consistent_and_maximal(seed):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(2, 2, 4, 7, 6, generator=g, dtype=torch.float64) * 2
    d = MODEL.crf.distribution(phi)
    found = detect_people(d, MODEL, overlap=0.3, candidates=1000)
    best = d.root_max_scores.amax(1)
    for b, people in enumerate(found):
        assert people, "every image has a best figure"
        scores = [p.score for p in people]
        assert scores == sorted(scores, reverse=True)
        for p in people:
            t, y, x = p.root
            assert p.score == pytest.approx(float(d.root_max_scores[b, t, y, x]))
            assert p.score == pytest.approx(float(best[b, y, x]))  # the best orientation there
            pose_score = MODEL.crf.distribution(phi[b : b + 1]).score(p.pose[None]).detach()
            assert float(pose_score) == pytest.approx(p.score)
        for i, p in enumerate(people):
            assert all(box_overlap(p.box, q.box) <= 0.3 for q in people[i + 1 :])
        # nothing left out could have been kept: every peak overlaps a better kept box
        everyone = detect_people(d, MODEL, overlap=1.0, candidates=1000)[b]
        kept_roots = {p.root for p in people}
        for other in everyone:
            if other.root not in kept_roots:
                assert any(box_overlap(other.box, p.box) > 0.3 and p.score >= other.score for p in people)


def test_nothing_supported_finds_nobody():
    phi = torch.full((1, 2, 4, 5, 5), -math.inf, dtype=torch.float64)
    assert detect_people(MODEL.crf.distribution(phi), MODEL) == [[]]


def test_box_overlap_by_hand():
    a = np.array([0.0, 0.0, 4.0, 2.0])
    assert box_overlap(a, a) == 1.0
    assert box_overlap(a, np.array([4.0, 0.0, 5.0, 2.0])) == 0.0  # touching
    assert box_overlap(a, np.array([2.0, 1.0, 6.0, 3.0])) == pytest.approx(2.0 / 14.0)
    assert box_overlap(np.zeros(4), np.zeros(4)) == 0.0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"max_people": 0}, "max_people must be a positive int"),
        ({"overlap": 1.5}, r"overlap must lie in \[0, 1\]"),
        ({"candidates": 0}, "candidates must be a positive int"),
        ({"margin": -0.1}, "margin must be >= 0"),
        ({"containment": -0.1}, r"containment must lie in \[0, 1\]"),
    ],
)
def test_bad_settings_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        detect_people(MODEL.crf.distribution(two_figures()), MODEL, **options)


def test_a_distribution_of_another_model_is_refused():
    other = toy_model(num_orientations=6)
    d = other.crf.distribution(torch.zeros(1, 2, 6, 4, 4))
    with pytest.raises(ValueError, match=r"not of this model \(K = 2, T = 4\)"):
        detect_people(d, MODEL)


def folded_inside() -> torch.Tensor:
    """:func:`two_figures` and a shorter figure inside the first's box: its body two cells lower,
    its tail folded back up over it (a partial duplicate of the first person)."""
    phi = two_figures()
    phi[0, 0, 0, 3, 1] = phi[0, 1, 2, 6, 1] = 4.5
    return phi


def test_a_partial_figure_inside_a_better_box_is_suppressed_by_containment():
    d = MODEL.crf.distribution(folded_inside())
    everyone = detect_people(d, MODEL, threshold=1.0, overlap=1.0, containment=1.0)[0]
    assert [p.root for p in everyone] == [(0, 1, 1), (0, 3, 1), (0, 5, 7)]
    inside = everyone[1]
    assert box_containment(inside.box, everyone[0].box) == 1.0  # wholly inside the first box
    assert 0.5 < box_overlap(inside.box, everyone[0].box) < 0.7
    assert [p.root for p in detect_people(d, MODEL, threshold=1.0, overlap=0.7, containment=1.0)[0]] == [
        (0, 1, 1),
        (0, 3, 1),
        (0, 5, 7),
    ]  # intersection over union alone keeps it
    assert [p.root for p in detect_people(d, MODEL, threshold=1.0, overlap=0.7, containment=0.9)[0]] == [
        (0, 1, 1),
        (0, 5, 7),
    ]


def test_box_containment_by_hand():
    outer = np.array([0.0, 0.0, 10.0, 10.0])
    assert box_containment(outer, np.array([2.0, 2.0, 4.0, 5.0])) == 1.0
    assert box_containment(np.array([2.0, 2.0, 4.0, 5.0]), outer) == 1.0  # symmetric
    assert box_containment(outer, np.array([8.0, 0.0, 12.0, 10.0])) == pytest.approx(0.5)
    assert box_containment(outer, np.array([20.0, 0.0, 30.0, 10.0])) == 0.0
    assert box_containment(outer, np.array([1.0, 1.0, 1.0, 5.0])) == 0.0  # no area


@pytest.mark.parametrize("seed", range(3))
def test_suppress_keeps_exactly_the_boxes_no_better_kept_one_clashes_with(seed):
    rng = np.random.default_rng(seed)
    low = rng.uniform(0, 50, (30, 2))
    boxes = np.concatenate([low, low + rng.uniform(1, 30, (30, 2))], 1)
    scores = rng.normal(size=30)
    kept = suppress(boxes, scores, overlap=0.4, containment=0.7)
    assert [scores[i] for i in kept] == sorted(scores[kept], reverse=True)
    for i in range(30):
        better = [j for j in kept if scores[j] > scores[i]]
        assert (i in kept) == (not clashes(boxes[i], boxes[better], 0.4, 0.7))
    assert suppress(boxes, scores, 0.4, 0.7, max_people=2) == kept[:2]
    assert suppress(boxes, scores, overlap=1.0, containment=1.0) == list(np.argsort(-scores, kind="stable"))
