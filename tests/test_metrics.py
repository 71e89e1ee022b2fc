"""Hand-made cases with known answers for strict PCP, PCK and the perplexity score."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchparse.core.skeleton import HUMAN10_NAMES
from torchparse.data.base import PARSE_JOINTS
from torchparse.evaluation.metrics import (
    PARSE_STICKS,
    Stick,
    double_counting,
    mirror_pairs,
    pck,
    perplexity_score,
    sticks_from_part_tree,
    strict_pcp,
    summarize_double_counting,
    summarize_pck,
    summarize_pcp,
)
from torchparse.parsing.pose import PartTree

J = {name: j for j, name in enumerate(PARSE_JOINTS)}
S = {s.name: i for i, s in enumerate(PARSE_STICKS)}

# An upright person (x, y), y down. Stick lengths: torso 50 (shoulder midpoint (50, 35) to hip
# midpoint (50, 85)), head 20, upper arms 30, lower arms 25, upper legs 40, lower legs 35.
POSE = {
    "neck": (50, 30), "head_top": (50, 10),
    "right_shoulder": (40, 35), "left_shoulder": (60, 35),
    "right_elbow": (40, 65), "left_elbow": (60, 65),
    "right_wrist": (40, 90), "left_wrist": (60, 90),
    "right_hip": (44, 85), "left_hip": (56, 85),
    "right_knee": (44, 125), "left_knee": (56, 125),
    "right_ankle": (44, 160), "left_ankle": (56, 160),
}  # fmt: skip
LENGTHS = {
    "torso": 50, "head": 20, "left_upper_arm": 30, "left_lower_arm": 25, "right_upper_arm": 30,
    "right_lower_arm": 25, "left_upper_leg": 40, "left_lower_leg": 35, "right_upper_leg": 40,
    "right_lower_leg": 35,
}  # fmt: skip


def person() -> np.ndarray:
    return np.array([POSE[name] for name in PARSE_JOINTS], dtype=np.float64)


# -- sticks ---------------------------------------------------------------------------------------------


def test_parse_sticks_follow_the_human10_order_and_the_readme():
    assert tuple(s.name for s in PARSE_STICKS) == HUMAN10_NAMES
    torso = PARSE_STICKS[S["torso"]]
    assert sorted(torso.a) == sorted([J["left_shoulder"], J["right_shoulder"]])
    assert sorted(torso.b) == sorted([J["left_hip"], J["right_hip"]])
    assert PARSE_STICKS[S["head"]] == Stick("head", (J["neck"],), (J["head_top"],))
    assert PARSE_STICKS[S["right_lower_leg"]] == Stick("right_lower_leg", (J["right_knee"],), (J["right_ankle"],))
    assert PARSE_STICKS[S["left_upper_arm"]] == Stick("left_upper_arm", (J["left_shoulder"],), (J["left_elbow"],))
    # The hand-made person has the stick lengths the tests below rely on.
    gt = person()
    for s in PARSE_STICKS:
        length = np.linalg.norm(gt[list(s.b)].mean(0) - gt[list(s.a)].mean(0))
        assert length == pytest.approx(LENGTHS[s.name])


def test_sticks_from_part_tree_use_proximal_and_distal_keypoints():
    sticks = sticks_from_part_tree(PartTree.human10())
    assert tuple(s.name for s in sticks) == HUMAN10_NAMES
    assert sticks[0] == Stick("torso", (J["neck"],), (J["left_hip"], J["right_hip"]))
    assert sticks[1:] == PARSE_STICKS[1:]


def test_stick_rejects_empty_ends():
    with pytest.raises(ValueError, match="at least one joint"):
        Stick("bad", (), (1,))


# -- strict PCP -----------------------------------------------------------------------------------------

ONE = [Stick("s", (0,), (1,))]
GT_ONE = np.array([[[0.0, 0.0], [10.0, 0.0]]])  # a stick of length 10: threshold 5


@pytest.mark.parametrize(
    ("shift_a", "shift_b", "expected"),
    [
        ((4.9, 0.0), (0.0, 0.0), True),
        ((5.1, 0.0), (0.0, 0.0), False),
        ((0.0, 4.9), (0.0, -4.9), True),  # 0.49 stick lengths at both ends
        ((0.0, 5.1), (0.0, 5.1), False),
        ((4.9, 0.0), (0.0, 5.1), False),  # strict: both ends are needed
        ((0.0, 0.0), (-5.1, 0.0), False),
        ((3.0, 4.0), (-3.0, -4.0), True),  # distance exactly 5 counts as within
    ],
)
def test_strict_pcp_threshold_is_half_the_stick_length(shift_a, shift_b, expected):
    pred = GT_ONE + np.array([[shift_a, shift_b]])
    correct, valid = strict_pcp(pred, GT_ONE, ONE)
    assert correct.shape == valid.shape == (1, 1)
    assert correct.dtype == valid.dtype == np.bool_
    assert bool(valid[0, 0])
    assert bool(correct[0, 0]) is expected


def test_strict_pcp_swapped_ends_are_wrong():
    correct, valid = strict_pcp(GT_ONE[:, ::-1], GT_ONE, ONE)
    assert valid.all() and not correct.any()
    # Left and right arms swapped, on the person: all four arm sticks wrong, the rest right.
    gt = person()
    pred = gt.copy()
    for a, b in [("left_shoulder", "right_shoulder"), ("left_elbow", "right_elbow"), ("left_wrist", "right_wrist")]:
        pred[[J[a], J[b]]] = gt[[J[b], J[a]]]
    correct, _ = strict_pcp(pred[None], gt[None])
    arms = {"left_upper_arm", "left_lower_arm", "right_upper_arm", "right_lower_arm"}
    assert {n for n, i in S.items() if not correct[0, i]} == arms


@pytest.mark.parametrize("dx", [9.9, 12.4, 12.6, 15.1])
def test_strict_pcp_on_a_translated_person(dx):
    """Shifting every joint by dx makes exactly the sticks with 0.5 * length >= dx correct."""
    gt = person()
    correct, valid = strict_pcp((gt + np.array([dx, 0.0]))[None], gt[None])
    assert valid.all()
    expected = np.array([0.5 * LENGTHS[s.name] >= dx for s in PARSE_STICKS])
    np.testing.assert_array_equal(correct[0], expected)


def test_strict_pcp_averages_the_torso_ends():
    """Moving one shoulder by d moves the torso's end by d / 2 (threshold 25)."""
    gt = person()
    for d, expected in [(49.0, True), (51.0, False)]:
        pred = gt.copy()
        pred[J["left_shoulder"], 0] += d
        correct, _ = strict_pcp(pred[None], gt[None])
        assert bool(correct[0, S["torso"]]) is expected


def test_strict_pcp_excludes_unlabelled_sticks():
    gt = np.stack([person(), person()])
    gt[0, J["left_wrist"]] = np.nan
    labelled = np.ones((2, 14), dtype=bool)
    labelled[1, J["head_top"]] = False
    gt[1, J["head_top"]] = (0.0, 0.0)  # garbage coordinates of an unlabelled joint are ignored
    pred = np.stack([person(), person()])
    correct, valid = strict_pcp(pred, gt, labelled=labelled)
    expected_valid = np.ones((2, 10), dtype=bool)
    expected_valid[0, S["left_lower_arm"]] = False
    expected_valid[1, S["head"]] = False
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_array_equal(correct, expected_valid)  # perfect prediction, except where invalid
    torso = [Stick("torso", PARSE_STICKS[0].a, PARSE_STICKS[0].b)]
    gt[0, J["right_hip"]] = np.nan  # one joint of a midpoint end missing: the torso is undetermined
    _, valid = strict_pcp(pred, gt, torso, labelled=labelled)
    np.testing.assert_array_equal(valid[:, 0], [False, True])


def test_strict_pcp_nan_prediction_is_wrong_but_valid():
    pred = GT_ONE.copy()
    pred[0, 1] = np.nan
    correct, valid = strict_pcp(pred, GT_ONE, ONE)
    assert valid.all() and not correct.any()


def test_strict_pcp_accepts_tensors_and_checks_inputs():
    gt = torch.tensor(GT_ONE)
    correct, valid = strict_pcp(gt + 1.0, gt, ONE)
    assert isinstance(correct, np.ndarray) and correct.all() and valid.all()
    with pytest.raises(ValueError, match=r"\(N, J, 2\)"):
        strict_pcp(GT_ONE[0], GT_ONE[0], ONE)
    with pytest.raises(ValueError, match="same shape"):
        strict_pcp(GT_ONE[:, :1], GT_ONE, ONE)
    with pytest.raises(ValueError, match="only 2 joints"):
        strict_pcp(GT_ONE, GT_ONE)
    with pytest.raises(ValueError, match=r"labelled must have shape"):
        strict_pcp(GT_ONE, GT_ONE, ONE, labelled=np.ones((1, 3), dtype=bool))
    with pytest.raises(TypeError, match="boolean"):
        strict_pcp(GT_ONE, GT_ONE, ONE, labelled=np.ones((1, 2)))


def test_summarize_pcp_by_hand():
    """Two images, three sticks of length 10 (threshold 5):

    image 0: a correct, b wrong, c unlabelled; image 1: a wrong, b wrong, c correct.
    Per stick: a 1/2 = 50 %, b 0/2 = 0 %, c 1/1 = 100 %; overall 2 correct of 5 valid = 40 %.
    """
    sticks = [Stick("a", (0,), (1,)), Stick("b", (2,), (3,)), Stick("c", (4,), (5,))]
    gt = np.array([[[0, 0], [10, 0], [0, 20], [10, 20], [0, 40], [10, 40]]] * 2, dtype=np.float64)
    gt[0, 5] = np.nan
    pred = gt.copy()
    pred[0, 2] += (0, 6)  # b wrong in image 0
    pred[1, 0] += (6, 0)  # a wrong in image 1
    pred[1, 3] += (-6, 0)  # b wrong in image 1
    pred[0, 4] += (100, 100)  # c unlabelled in image 0: does not count however wrong
    correct, valid = strict_pcp(pred, gt, sticks)
    np.testing.assert_array_equal(correct, [[True, False, False], [False, False, True]])
    np.testing.assert_array_equal(valid, [[True, True, False], [True, True, True]])
    summary = summarize_pcp(correct, valid, sticks)
    assert summary == pytest.approx({"a": 50.0, "b": 0.0, "c": 100.0, "overall": 40.0})
    assert summarize_pcp(correct, valid, ["a", "b", "c"]) == summary


def test_summarize_pcp_nan_for_never_labelled_and_input_checks():
    correct = np.array([[True, False]])
    valid = np.array([[True, False]])
    summary = summarize_pcp(correct, valid, ["x", "y"])
    assert summary["x"] == 100.0 and math.isnan(summary["y"]) and summary["overall"] == 100.0
    with pytest.raises(ValueError, match="one entry per column"):
        summarize_pcp(correct, valid, ["x"])
    with pytest.raises(ValueError, match="overall"):
        summarize_pcp(correct, valid, ["overall", "y"])
    with pytest.raises(ValueError, match="valid is False"):
        summarize_pcp(np.array([[True, True]]), valid, ["x", "y"])
    nothing = summarize_pcp(np.zeros((1, 2), bool), np.zeros((1, 2), bool), ["x", "y"])
    assert math.isnan(nothing["overall"])


def test_perfect_prediction_scores_100_on_the_person():
    gt = person()[None].repeat(3, 0)
    summary = summarize_pcp(*strict_pcp(gt, gt))
    assert set(summary) == {*HUMAN10_NAMES, "overall"}
    assert all(v == 100.0 for v in summary.values())


# -- PCK ------------------------------------------------------------------------------------------------


def box_gt() -> np.ndarray:
    """One image, three joints spanning a box 100 wide and 50 high: threshold 0.1 * 100 = 10."""
    return np.array([[[0.0, 0.0], [100.0, 50.0], [30.0, 20.0]]])


@pytest.mark.parametrize(("fraction", "expected"), [(0.099, True), (0.101, False)])
def test_pck_boundary(fraction, expected):
    gt = box_gt()
    pred = gt.copy()
    pred[0, 2, 1] += fraction * 100  # joint 2 off by fraction x box size, along y
    pred[0, 0] += np.array([0.6, 0.8]) * fraction * 100  # joint 0 off diagonally
    correct, valid = pck(pred, gt)
    assert correct.shape == valid.shape == (1, 3) and valid.all()
    np.testing.assert_array_equal(correct[0], [expected, True, expected])


def test_pck_box_uses_the_larger_side_and_alpha():
    gt = np.array([[[0.0, 0.0], [20.0, 200.0]]])  # tall box: size 200
    pred = gt + np.array([[[0.0, 19.0], [21.0, 0.0]]])
    correct, _ = pck(pred, gt)
    np.testing.assert_array_equal(correct[0], [True, False])  # threshold 20
    correct, _ = pck(pred, gt, alpha=0.2)  # threshold 40
    assert correct.all()
    with pytest.raises(ValueError, match="alpha"):
        pck(pred, gt, alpha=0.0)


def test_pck_unlabelled_joints_are_excluded_and_do_not_stretch_the_box():
    gt = np.concatenate([box_gt(), [[[1000.0, 1000.0]]]], 1)  # a far-away fourth joint ...
    labelled = np.array([[True, True, True, False]])  # ... that is not labelled
    pred = gt.copy()
    pred[0, 1, 0] += 10.5  # wrong within the 100-px box, right if the box were stretched
    correct, valid = pck(pred, gt, labelled=labelled)
    np.testing.assert_array_equal(valid[0], [True, True, True, False])
    np.testing.assert_array_equal(correct[0], [True, False, True, False])
    gt[0, 3] = np.nan  # the same with nan instead of a mask
    correct2, valid2 = pck(pred, gt)
    np.testing.assert_array_equal(correct2, correct)
    np.testing.assert_array_equal(valid2, valid)


def test_pck_boxes_are_per_image_and_summary_by_hand():
    """Image 0: box 100, joints off by 5, 15, 0 -> T F T; image 1: box 10, off by 0.5, 2, unlabelled -> T F -.

    Per joint: 100 %, 0 %, 100 % (1 of 1); overall 3 of 5 = 60 %.
    """
    gt = np.array([[[0, 0], [100, 0], [50, 50]], [[0, 0], [10, 5], [np.nan, np.nan]]], dtype=np.float64)
    pred = np.nan_to_num(gt.copy())
    pred[0, 0, 0] += 5
    pred[0, 1, 1] += 15
    pred[1, 0, 0] += 0.5
    pred[1, 1, 1] += 2
    correct, valid = pck(pred, gt)
    np.testing.assert_array_equal(correct, [[True, False, True], [True, False, False]])
    np.testing.assert_array_equal(valid, [[True, True, True], [True, True, False]])
    summary = summarize_pck(correct, valid, ["p", "q", "r"])
    assert summary == pytest.approx({"p": 100.0, "q": 0.0, "r": 100.0, "overall": 60.0})


def test_pck_image_with_nothing_labelled():
    gt = np.full((1, 14, 2), np.nan)
    correct, valid = pck(np.zeros((1, 14, 2)), gt)
    assert not correct.any() and not valid.any()
    assert math.isnan(summarize_pck(correct, valid)["overall"])


# -- perplexity -------------------------------------------------------------------------------------------


def test_perplexity_score_excludes_and_counts_unsupported():
    score = perplexity_score(torch.tensor([-1.0, -3.0, float("-inf"), -2.0]))
    assert score == {"mean_neg_log_prob": 2.0, "num_images": 4, "num_scored": 3, "num_unsupported": 1}
    score = perplexity_score(np.array([-np.inf, -np.inf]))
    assert math.isnan(score["mean_neg_log_prob"]) and score["num_unsupported"] == 2
    assert perplexity_score([-0.5])["mean_neg_log_prob"] == 0.5


def test_perplexity_score_rejects_nan_and_bad_shapes():
    with pytest.raises(ValueError, match="nan"):
        perplexity_score([-1.0, float("nan")])
    with pytest.raises(ValueError, match="nan or \\+inf"):
        perplexity_score([float("inf")])
    with pytest.raises(ValueError, match=r"\(N,\)"):
        perplexity_score(np.zeros((2, 2)))


# -- double counting ---------------------------------------------------------------------------------


def _wide_person() -> np.ndarray:
    pose = person()
    pose[[J["left_ankle"], J["left_knee"], J["left_wrist"], J["left_elbow"]], 0] += 20  # pairs 32 px apart
    return pose[None]


def test_mirror_pairs_of_the_human_and_of_a_tree_without_sides():
    from torchparse.core.skeleton import PARSE_MIRROR

    pairs = mirror_pairs(PARSE_JOINTS, PARSE_MIRROR)
    assert pairs["ankles"] == (J["right_ankle"], J["left_ankle"])
    assert pairs["wrists"] == (J["right_wrist"], J["left_wrist"])
    assert len(pairs) == 6 and "necks" not in pairs
    assert mirror_pairs(["a", "b", "c"], [0, 2, 1]) == {"b/c": (1, 2)}
    assert mirror_pairs(["a", "b"], [0, 1]) == {}


@pytest.mark.parametrize(("moved", "expected"), [(0.0, True), (6.0, True), (6.5, False), (32.0, False)])
def test_double_counting_threshold_is_a_fifth_of_the_true_distance(moved, expected):
    gt = _wide_person()  # the ankles 32 px apart: threshold 6.4 px
    pred = gt.copy()
    pred[0, J["left_ankle"]] = pred[0, J["right_ankle"]] + [moved, 0.0]
    counted, valid = double_counting(pred, gt, {"ankles": (J["right_ankle"], J["left_ankle"])})
    assert valid.tolist() == [[True]] and counted.tolist() == [[expected]]


def test_double_counting_skips_close_or_unlabelled_pairs_and_summarizes():
    gt = np.concatenate([_wide_person(), person()[None], _wide_person()])  # image 1: ankles 12 px apart
    labelled = np.ones(gt.shape[:2], dtype=bool)
    labelled[2, J["left_knee"]] = False
    pred = gt.copy()
    pred[:, J["left_ankle"]] = pred[:, J["right_ankle"]]  # every image puts both ankles on one spot
    pred[:, J["left_knee"]] = pred[:, J["right_knee"]]
    pairs = {"ankles": (J["right_ankle"], J["left_ankle"]), "knees": (J["right_knee"], J["left_knee"]),
             "wrists": (J["right_wrist"], J["left_wrist"])}  # fmt: skip
    counted, valid = double_counting(pred, gt, pairs, labelled)
    assert valid.tolist() == [[True, True, True], [False, False, False], [True, False, True]]
    assert counted.tolist() == [[True, True, False], [False, False, False], [True, False, False]]
    summary = summarize_double_counting(counted, valid, list(pairs))
    assert summary == {"ankles": 100.0, "knees": 100.0, "wrists": 0.0, "overall": 60.0}
    assert double_counting(pred, gt, pairs, labelled, min_distance=5)[1][1].all()  # 12 px now counts


def test_double_counting_checks_its_inputs():
    gt = _wide_person()
    with pytest.raises(ValueError, match="fraction"):
        double_counting(gt, gt, {"ankles": (0, 5)}, fraction=1.5)
    with pytest.raises(ValueError, match=r"outside 0\.\.13"):
        double_counting(gt, gt, {"ankles": (0, 14)})
    with pytest.raises(ValueError, match="same shape"):
        double_counting(gt[:, :13], gt, {"ankles": (0, 5)})


def test_limb_end_pairs_are_the_mirrored_single_distal_keypoints():
    from torchparse.evaluation.metrics import limb_end_pairs

    pairs = limb_end_pairs(PartTree.human10())
    assert pairs == {
        "ankles": (J["right_ankle"], J["left_ankle"]),
        "knees": (J["right_knee"], J["left_knee"]),
        "wrists": (J["right_wrist"], J["left_wrist"]),
        "elbows": (J["right_elbow"], J["left_elbow"]),
    }
