"""Canvases of several people (torchparse.data.crowds) and the detection scores on them
(torchparse.evaluation.metrics), on hand-made cases with numbers worked out by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from crowds import main, validation_canvases

from torchparse.data import Crowd, CrowdCanvases, Example, ImageRange, JointDataset, ParseDataset, joint_boxes
from torchparse.evaluation.metrics import (
    Detections,
    average_precision,
    box_iou,
    match_detections,
    matched_pcp,
    precision_recall,
    score_crowds,
    strict_pcp,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

# the inputs a metric may get: NumPy float64 and torch tensors of either precision
KINDS = ["numpy", torch.float32, torch.float64]


def as_kind(x, kind):
    x = np.asarray(x, dtype=np.float64)
    return x if kind == "numpy" else torch.tensor(x, dtype=kind)


# ---------------------------------------------------------------- a source whose pixels say where they are


class Ramps(JointDataset):
    """Images 50 x 40 whose red is 4 x and green 4 y (so a pixel tells its source position to a
    quarter pixel) and whose blue names the example; 14 joints inside, away from the edges."""

    joint_names = tuple(f"j{j}" for j in range(14))
    mirror_map = tuple(range(14))

    def __init__(self, n: int, unlabelled: tuple[int, ...] = ()) -> None:
        rng = np.random.default_rng(7)
        self.joints = [np.c_[rng.uniform(10, 30, 14), rng.uniform(10, 40, 14)] for _ in range(n)]
        self.unlabelled = unlabelled

    def __len__(self) -> int:
        return len(self.joints)

    def __getitem__(self, i: int) -> Example:
        ys, xs = np.mgrid[0:50, 0:40]
        image = np.stack([4 * xs, 4 * ys, np.full_like(xs, 20 + 10 * i)], -1).astype(np.uint8)
        flags = np.isfinite(self.joints[i]).all(-1) & (i not in self.unlabelled)
        joints = np.where(flags[:, None], self.joints[i], np.nan)
        return Example(image, joints, visible=flags.copy(), labelled=flags, name=f"ramp{i}.png")


def pixel(image: np.ndarray, x: float, y: float) -> np.ndarray:
    return image[round(y), round(x)].astype(np.float64)


@pytest.mark.parametrize("factor", [1.0, 3.0])
def test_a_canvas_joint_lies_on_the_pixel_its_source_joint_showed(factor):
    source = Ramps(6)
    crowds = CrowdCanvases(source, 3, people=(2,), size=(360, 400), scale_range=(factor, factor), max_overlap=0.0)
    for crowd in crowds:
        assert crowd.image.shape == (360, 400, 3) and crowd.image.dtype == np.uint8
        np.testing.assert_allclose(crowd.scales, factor)
        for k, s in enumerate(crowd.sources):
            truth = source.joints[s]
            for (x, y), (sx, sy) in zip(crowd.joints[k], truth, strict=True):
                value = pixel(crowd.image, x, y)
                assert value[2] == 20 + 10 * s  # the person's own pixels
                # the canvas pixel centre nearest the joint shows the source point (x - round(x)) / factor away:
                # a half-pixel slip in the mapping would be 1 / factor - ... >= 1/3 source pixel off
                expected = np.array([sx + (round(x) - x) / factor, sy + (round(y) - y) / factor])
                np.testing.assert_allclose(value[:2] / 4, expected, atol=0.2)


def test_people_pasted_later_cover_earlier_ones_and_their_joints_are_marked_hidden():
    source = Ramps(8)
    crowds = CrowdCanvases(source, 12, people=(4,), size=(130, 130), scale_range=(1.0, 1.6), max_overlap=0.5, feather=0)
    hidden = 0
    for crowd in crowds:
        assert crowd.visible.shape == crowd.labelled.shape == (4, 14)
        for k, s in enumerate(crowd.sources):
            for (x, y), seen in zip(crowd.joints[k], crowd.visible[k], strict=True):
                shown = pixel(crowd.image, x, y)[2]
                if seen:
                    assert shown == 20 + 10 * s
                else:
                    hidden += 1
                    assert shown in {20 + 10 * int(t) for t in crowd.sources[k + 1 :]}
        assert crowd.visible[-1].all()  # nobody covers the last one
    assert hidden > 0  # the canvases are crowded enough for the check to bite


def test_boxes_are_the_joint_boxes_and_every_person_lies_inside_the_canvas():
    crowds = CrowdCanvases(Ramps(5), 4, people=(1, 2, 3), size=(200, 240), scale_range=(0.5, 2.0), box_margin=0.2)
    for crowd in crowds:
        np.testing.assert_array_equal(crowd.boxes, joint_boxes(crowd.joints, crowd.labelled, 0.2, (200, 240)))
        assert (crowd.boxes[:, :2] <= crowd.joints.min(1)).all() and (crowd.boxes[:, 2:] >= crowd.joints.max(1)).all()
        assert (crowd.joints >= 0).all() and (crowd.joints[..., 0] <= 239).all() and (crowd.joints[..., 1] <= 199).all()
        assert ((crowd.scales > 0.5 * 0.95) & (crowd.scales < 2.0 * 1.05)).all()
    assert [c.num_people for c in crowds] == [1, 2, 3, 1]


def test_canvases_are_deterministic_and_use_every_source_equally():
    source = Ramps(6)
    a, b = CrowdCanvases(source, 6, people=(3,), seed=4), CrowdCanvases(source, 6, people=(3,), seed=4)
    other = CrowdCanvases(source, 6, people=(3,), seed=5)
    assert isinstance(a[0], Crowd) and a[0].name == "crowd_4_00000.png"
    for i in range(6):
        np.testing.assert_array_equal(a[i].image, b[i].image)
        np.testing.assert_array_equal(a[i].joints, b[i].joints)
        assert len(set(a[i].sources.tolist())) == 3  # distinct people in a canvas
    np.testing.assert_array_equal(a[-1].image, a[5].image)
    assert np.bincount(np.concatenate([c.sources for c in a]), minlength=6).tolist() == [3] * 6
    assert any(not np.array_equal(a[i].image, other[i].image) for i in range(6))
    assert a.joint_names == source.joint_names and a[2].source_names == tuple(f"ramp{s}.png" for s in a[2].sources)


def test_unlabelled_joints_stay_unlabelled_and_nan():
    source = Ramps(3)
    source.joints[1][[0, 5]] = np.nan
    crowd = CrowdCanvases(source, 1, people=(3,), size=(300, 300), scale_range=(1, 1))[0]
    k = int(np.flatnonzero(crowd.sources == 1)[0])
    assert np.isnan(crowd.joints[k, [0, 5]]).all() and np.isfinite(crowd.boxes).all()
    assert not crowd.labelled[k, [0, 5]].any() and crowd.labelled.sum() == 3 * 14 - 2
    assert not crowd.visible[k, [0, 5]].any()


def test_bad_canvases_are_refused_with_a_reason():
    source = Ramps(3)
    with pytest.raises(ValueError, match="fewer than the 4 people"):
        CrowdCanvases(source, 1, people=(4,))
    with pytest.raises(ValueError, match="scale_range"):
        CrowdCanvases(source, 1, scale_range=(2, 1))
    with pytest.raises(ValueError, match="max_overlap"):
        CrowdCanvases(source, 1, max_overlap=1.5)
    with pytest.raises(ValueError, match="people must be"):
        CrowdCanvases(source, 1, people=())
    with pytest.raises(ValueError, match="could not place 3 people on a 60 x 60 canvas in 20 layouts"):
        CrowdCanvases(source, 1, people=(3,), size=(60, 60), scale_range=(1, 1), max_overlap=0, tries=20)[0]
    with pytest.raises(ValueError, match="no labelled joint"):
        CrowdCanvases(Ramps(3, unlabelled=(0, 1, 2)), 1, people=(1,))[0]
    with pytest.raises(IndexError):
        CrowdCanvases(source, 2, people=(1,))[2]


def test_joint_boxes_by_hand():
    joints = np.array([[[10.0, 20.0], [30.0, 60.0]], [[5.0, 5.0], [np.nan, np.nan]], [[1.0, 1.0], [2.0, 2.0]]])
    labelled = np.array([[True, True], [True, True], [False, False]])
    boxes = joint_boxes(joints, labelled, margin=0.5)
    np.testing.assert_array_equal(boxes[0], [-10.0, 0.0, 50.0, 80.0])
    np.testing.assert_array_equal(boxes[1], [5.0, 5.0, 5.0, 5.0])  # one joint: an empty box
    assert np.isnan(boxes[2]).all()
    with pytest.raises(ValueError, match=r"\(P, J, 2\)"):
        joint_boxes(joints[0])
    with pytest.raises(ValueError, match="labelled"):
        joint_boxes(joints, labelled[:1])


@pytest.mark.skipif(not (DATA / "PARSE").is_dir(), reason="../shared/data/PARSE not found")
def test_canvases_of_parse_validation_images():
    source = ImageRange(ParseDataset(DATA / "PARSE", split="train"), 80, 100)
    crowds = CrowdCanvases(source, 4, people=(1, 2, 3, 4), seed=0)
    crowd = crowds[3]
    assert crowd.image.shape == (600, 800, 3) and crowd.joints.shape == (4, 14, 2) and crowd.boxes.shape == (4, 4)
    assert crowd.source_names == tuple(source[int(s)].name for s in crowd.sources)
    assert (crowd.scales >= 1 / 3 * 0.95).all() and (crowd.scales <= 3 * 1.05).all()


# ---------------------------------------------------------------- box IoU


@pytest.mark.parametrize("kind", KINDS)
def test_box_iou_by_hand(kind):
    a = as_kind([[0, 0, 2, 2], [0, 0, 4, 4], [0, 0, 0, 0]], kind)
    b = as_kind([[1, 0, 3, 2], [1, 1, 3, 3], [2, 0, 4, 2], [0, 0, 0, 0]], kind)
    expected = [
        [2 / 6, 1 / 7, 0.0, 0.0],  # half overlap; a corner (1 of 4 + 4 - 1); touching edges; an empty box
        [4 / 16, 4 / 16, 4 / 16, 0.0],  # the 2 x 2 boxes lie inside the 4 x 4 one
        [0.0, 0.0, 0.0, 0.0],  # two empty boxes: union 0, IoU 0
    ]
    np.testing.assert_allclose(box_iou(a, b), expected, rtol=1e-12)
    assert np.isnan(box_iou([[0, 0, 1, 1]], [[np.nan, 0, 1, 1]])).all()
    with pytest.raises(ValueError, match="x0 <= x1"):
        box_iou([[2, 0, 1, 1]], [[0, 0, 1, 1]])
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        box_iou([[0, 0, 1]], [[0, 0, 1, 1]])


# ---------------------------------------------------------------- matching


@pytest.mark.parametrize("kind", KINDS)
def test_matching_by_hand(kind):
    truth = as_kind([[0, 0, 10, 10], [20, 0, 30, 10]], kind)
    # more detections than people: person 0 twice, person 1 once, and one on nobody
    found = as_kind([[0, 0, 10, 9], [1, 0, 10, 10], [20, 0, 29, 10], [50, 50, 60, 60]], kind)
    assert match_detections(found, as_kind([0.5, 0.9, 0.2, 0.7], kind), truth).tolist() == [-1, 0, 1, -1]
    # equal scores (and equal IoUs): the given order decides
    assert match_detections(found[:2], as_kind([0.5, 0.5], kind), truth).tolist() == [0, -1]
    assert match_detections(found[[1, 0]], as_kind([0.5, 0.5], kind), truth).tolist() == [0, -1]


def test_matching_takes_the_best_person_still_free():
    truth = [[0, 0, 10, 10], [2, 0, 12, 10]]
    # the second detection overlaps person 0 most (IoU 95/105) and person 1 well (85/115), but
    # person 0 is taken by the first: it matches person 1
    found = [[0, 0, 10, 10], [0.5, 0, 10.5, 10]]
    iou = box_iou(found, truth)
    assert iou[1, 0] > iou[1, 1] >= 0.5
    assert match_detections(found, [2.0, 1.0], truth).tolist() == [0, 1]
    # a detection equally close to two free people takes the first
    assert match_detections([[1, 0, 11, 10]], [1.0], truth).tolist() == [0]


def test_matching_threshold_edges_and_empty_cases():
    truth = [[0, 0, 10, 10]]
    half = [[0, 0, 10, 5]]  # IoU exactly 0.5
    assert match_detections(half, [1.0], truth).tolist() == [0]
    assert match_detections(half, [1.0], truth, iou_threshold=0.51).tolist() == [-1]
    assert match_detections(np.zeros((0, 4)), np.zeros(0), truth).shape == (0,)
    assert match_detections(half, [1.0], np.zeros((0, 4))).tolist() == [-1]
    with pytest.raises(ValueError, match="one per detection"):
        match_detections(half, [1.0, 2.0], truth)
    with pytest.raises(ValueError, match="nan"):
        match_detections(half, [math.nan], truth)
    with pytest.raises(ValueError, match="iou_threshold"):
        match_detections(half, [1.0], truth, iou_threshold=0)


# ---------------------------------------------------------------- precision, recall, AP


@pytest.mark.parametrize("kind", KINDS)
def test_precision_recall_and_average_precision_by_hand(kind):
    scores = as_kind([1.0, 3.0, 2.0, 2.0], kind)
    hits = np.array([True, False, True, False])
    t, p, r = precision_recall(scores, hits, num_true=3)
    assert t.tolist() == [3.0, 2.0, 1.0]  # the two detections of score 2 enter together
    np.testing.assert_allclose(p, [0.0, 1 / 3, 2 / 4])
    np.testing.assert_allclose(r, [0.0, 1 / 3, 2 / 3])
    # envelope 1/2 at every point: AP = (1/3) (1/2) + (1/3) (1/2)
    assert average_precision(scores, hits, 3) == pytest.approx(1 / 3)
    # everything found, in the right order
    assert average_precision(as_kind([3.0, 2.0], kind), [True, True], 2) == pytest.approx(1.0)
    # a false detection above the true ones: recall 1/2 at precision 1/2, then 1 at 2/3
    assert average_precision(as_kind([3.0, 2.0, 1.0], kind), [False, True, True], 2) == pytest.approx(2 / 3)
    # one of four people found, first: the recall never reached counts as precision 0
    assert average_precision(as_kind([5.0], kind), [True], 4) == pytest.approx(0.25)


def test_precision_recall_without_detections_or_people():
    t, p, r = precision_recall(np.zeros(0), np.zeros(0, bool), 2)
    assert t.shape == p.shape == r.shape == (0,)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 2) == 0.0
    assert math.isnan(average_precision([1.0], [False], 0))
    assert np.isnan(precision_recall([1.0], [False], 0)[2]).all()
    with pytest.raises(TypeError, match="boolean"):
        precision_recall([1.0], [1], 1)
    with pytest.raises(ValueError, match="num_true"):
        precision_recall([1.0], [True], -1)


# ---------------------------------------------------------------- the pose of each person found


def person(shift: float) -> np.ndarray:
    """14 joints spread over 130 x 130 pixels, ``shift`` pixels right."""
    return np.arange(28.0).reshape(14, 2) * 10 + [shift, 0]


def test_matched_pcp_counts_a_missed_person_wrong():
    truth = np.stack([person(0), person(500)])
    labelled = np.ones((2, 14), bool)
    labelled[1, 13] = False  # person 1's head top unlabelled: its head stick is not scored
    pred = person(500)[None].copy()
    pred[0, 6] += 1000  # its right wrist far off: the right lower arm is wrong
    correct, valid, found = matched_pcp(pred, [1], truth, labelled)
    assert found.tolist() == [False, True]
    assert valid.sum(1).tolist() == [10, 9] and correct.sum(1).tolist() == [0, 8]
    reference, _ = strict_pcp(pred, truth[1:], labelled=labelled[1:])
    np.testing.assert_array_equal(correct[1], reference[0])
    with pytest.raises(ValueError, match="distinct"):
        matched_pcp(np.stack([pred[0], pred[0]]), [1, 1], truth)
    with pytest.raises(ValueError, match="distinct"):
        matched_pcp(pred, [2], truth)


class Truth:
    def __init__(self, *people: np.ndarray) -> None:
        self.joints = np.stack(people)
        self.labelled = np.ones(self.joints.shape[:2], bool)
        self.boxes = joint_boxes(self.joints)


def detections(*found: tuple[np.ndarray, float]) -> Detections:
    joints = np.stack([j for j, _ in found]) if found else np.zeros((0, 14, 2))
    return Detections(joint_boxes(joints) if found else np.zeros((0, 4)), np.array([s for _, s in found]), joints)


def test_score_crowds_by_hand():
    wrong_head = person(500).copy()
    wrong_head[13] += [0, 40]  # the head top off: 9 of 10 sticks right, the box still overlaps
    truths = [Truth(person(0)), Truth(person(0), person(500)), Truth(person(0), person(500))]
    found = [
        detections((person(0), 0.9)),  # 1 person: found exactly
        detections((wrong_head, 0.8), (person(0), 0.3), (person(0) + 3, 0.6)),  # 2 people: both, and a double
        detections(),  # 2 people: nothing found
    ]
    scores = score_crowds(truths, found)
    assert set(scores) == {"1", "2", "all"}
    one, two, every = scores["1"], scores["2"], scores["all"]
    assert (one["images"], one["people"], one["detections"]) == (1, 1, 1)
    assert (one["recall"], one["precision"], one["ap"], one["pcp"], one["pcp_found"]) == (100, 100, 100, 100, 100)
    assert (two["images"], two["people"], two["detections"]) == (2, 4, 3)
    assert wrong_head_overlaps(wrong_head)
    # person 1 by the 0.8 detection, person 0 by the 0.6 one; the 0.3 one is a double
    assert two["recall"] == 50.0 and two["precision"] == pytest.approx(200 / 3)
    # points (recall, precision): (1/4, 1), (2/4, 1), (2/4, 2/3): AP = 1/2
    assert two["ap"] == pytest.approx(50.0)
    assert two["pcp"] == pytest.approx(100 * 19 / 40) and two["pcp_found"] == pytest.approx(100 * 19 / 20)
    assert every["people"] == 5 and every["recall"] == 60.0 and every["precision"] == 75.0
    # pooled: scores 0.9 T, 0.8 T, 0.6 T, 0.3 F over 5 people: AP = 3/5
    assert every["ap"] == pytest.approx(60.0) and every["pcp"] == pytest.approx(100 * 29 / 50)


def wrong_head_overlaps(joints: np.ndarray) -> bool:
    return box_iou(joint_boxes(joints[None]), joint_boxes(person(500)[None]))[0, 0] >= 0.5


def test_score_crowds_threshold_and_missing_poses():
    truths = [Truth(person(0), person(500))]
    found = [detections((person(0), 0.9), (person(500), 0.2))]
    kept = score_crowds(truths, found, score_threshold=0.5)["2"]
    # the 0.2 detection is dropped from recall, precision and PCP, not from AP
    assert kept["detections"] == 1 and kept["recall"] == 50.0 and kept["precision"] == 100.0
    assert kept["ap"] == pytest.approx(100.0) and kept["pcp"] == pytest.approx(50.0)
    none_kept = score_crowds(truths, found, score_threshold=1.0)["2"]
    assert none_kept["detections"] == 0 and none_kept["recall"] == 0.0 and math.isnan(none_kept["precision"])
    assert none_kept["pcp"] == 0.0 and math.isnan(none_kept["pcp_found"])
    boxes_only = score_crowds(truths, [Detections(found[0].boxes, found[0].scores)])["2"]
    assert boxes_only["recall"] == 100.0 and math.isnan(boxes_only["pcp"])
    with pytest.raises(ValueError, match="one Detections per image"):
        score_crowds(truths, [])
    with pytest.raises(TypeError, match="Detections"):
        score_crowds(truths, [(found[0].boxes, found[0].scores)])


# ---------------------------------------------------------------- the benchmark's canvases and scoring


@pytest.mark.skipif(
    not ((DATA / "PARSE").is_dir() and (DATA / "lsp-train").is_dir()),
    reason="../shared/data PARSE, lsp-train not found",
)
def test_the_benchmark_scores_the_truth_fully_and_a_predictions_file_as_written(tmp_path, capsys):
    sets = validation_canvases(DATA, limit=1)
    assert [(s, n, len(c)) for s, n, c in sets] == [(s, n, 1) for s in ("PARSE", "LSP") for n in (1, 2, 3, 4)]
    assert [c[0][1].num_people for *_, c in sets] == [1, 2, 3, 4] * 2
    written, table = tmp_path / "truth.json", tmp_path / "table.json"
    args = ["--limit", "1", "--data", str(DATA)]
    assert (
        main([*args, "--predictor", "truth", "--write-predictions", str(written), "--write-canvases", str(tmp_path)])
        == 0
    )
    assert "PARSE 4" in capsys.readouterr().out and (tmp_path / "LSP-3-000.png").is_file()
    # read back, the file scores as the truth did; with one canvas's people dropped, its recall falls
    entries = json.loads(written.read_text())
    entries["PARSE-2-000.png"]["people"] = entries["PARSE-2-000.png"]["people"][:1]
    written.write_text(json.dumps(entries))
    assert main([*args, "--predictions", str(written), "--json", str(table)]) == 0
    rows = json.loads(table.read_text())["rows"]
    assert rows["PARSE 1"]["recall"] == rows["LSP all"]["pcp"] == rows["both 4"]["ap"] == 100.0
    assert rows["PARSE 2"]["recall"] == 50.0 and rows["PARSE 2"]["precision"] == 100.0
    assert rows["both all"]["people"] == 20 and rows["both all"]["recall"] == pytest.approx(100 * 19 / 20)
