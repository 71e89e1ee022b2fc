"""Tests of the synthetic figures: determinism, geometry of the drawing against the joints,
colours shared by symmetric parts, any part tree."""

from __future__ import annotations

import numpy as np
import pytest

from torchparse.data.base import PARSE_JOINTS, PARSE_MIRROR, Example
from torchparse.data.synthetic import (
    HUMAN_REST_POSE,
    SyntheticFigures,
    generic_rest_pose,
    render_figure,
)
from torchparse.parsing.pose import PartSpec, PartTree


def animal_tree() -> PartTree:
    """A made-up four-part animal: body, a head ending between two ears, two legs whose hips the
    body does not place (they hang from it)."""
    keypoints = ("neck", "tail", "left_ear", "right_ear", "left_hip", "left_paw", "right_hip", "right_paw")
    parts = [
        PartSpec("body", None, ("neck",), ("tail",), 0.5),
        PartSpec("head", "body", ("neck",), ("left_ear", "right_ear"), 0.6),
        PartSpec("left_leg", "body", ("left_hip",), ("left_paw",), 0.3),
        PartSpec("right_leg", "body", ("right_hip",), ("right_paw",), 0.3),
    ]
    return PartTree(keypoints, parts, (0, 1, 3, 2, 6, 7, 4, 5))


TREES = {"human10": PartTree.human10(), "animal": animal_tree()}
FLAT = {"clutter": 30, "noise": 0.0, "textures": ("flat",)}  # exact part colours over clutter


def depth_inside(point: np.ndarray, ends: np.ndarray, width_ratio: float) -> float:
    """How far ``point`` ``(2,)`` lies inside the rectangle of a part with ``ends`` ``(2, 2)``
    (negative outside), written from the definition: along the axis from the proximal to the
    distal end, ``width_ratio * length`` wide."""
    axis = ends[1] - ends[0]
    length = np.linalg.norm(axis)
    unit = axis / length
    rel = point - ends[0]
    along = rel @ unit
    across = abs(rel @ np.array([-unit[1], unit[0]]))
    return min(along, length - along, 0.5 * width_ratio * length - across)


def same(a: Example, b: Example) -> bool:
    return (
        np.array_equal(a.image, b.image)
        and np.array_equal(a.joints, b.joints)
        and a.name == b.name
        and a.meta["draw_order"] == b.meta["draw_order"]
    )


# ------------------------------------------------------------------------------------------------
# Determinism and the data set interface
# ------------------------------------------------------------------------------------------------


def test_example_fields():
    ds = SyntheticFigures(3, seed=7)
    ex = ds[1]
    assert len(ds) == 3
    assert ex.image.shape == (160, 128, 3) and ex.image.dtype == np.uint8
    assert ex.joints.shape == (14, 2) and ex.joints.dtype == np.float64
    assert ex.visible.all() and ex.labelled.all() and ex.visible.shape == (14,)
    assert ex.name == "synthetic_7_00001.png"
    assert tuple(ds.joint_names) == PARSE_JOINTS and tuple(ds.mirror_map) == PARSE_MIRROR
    assert ex.meta["colours"].shape == (10, 3) and ex.meta["colours"].dtype == np.uint8


def test_same_seed_and_index_give_the_same_example():
    a, b = SyntheticFigures(5, seed=3), SyntheticFigures(5, seed=3)
    assert same(a[2], a[2]) and same(a[2], b[2])
    assert same(a[-1], a[4])


def test_access_order_does_not_matter():
    a, b = SyntheticFigures(6, seed=1), SyntheticFigures(6, seed=1)
    first = {i: a[i] for i in (5, 0, 3, 3, 1)}
    second = {i: b[i] for i in (0, 1, 3, 5)}
    assert all(same(first[i], second[i]) for i in second)


def test_seeds_and_indices_differ():
    a, b = SyntheticFigures(2, seed=0)[0], SyntheticFigures(2, seed=1)[0]
    c = SyntheticFigures(2, seed=0)[1]
    for other in (b, c):
        assert not np.array_equal(a.image, other.image)
        assert not np.allclose(a.joints, other.joints)


def test_index_errors_and_iteration():
    ds = SyntheticFigures(3)
    with pytest.raises(IndexError):
        ds[3]
    with pytest.raises(IndexError):
        ds[-4]
    assert len(list(ds)) == 3


def test_settings_other_than_the_pose_keep_the_pose():
    plain = SyntheticFigures(4, seed=2, clutter=0, noise=0.0, textures="flat")
    busy = SyntheticFigures(4, seed=2, clutter=60, noise=10.0)
    for i in range(4):
        np.testing.assert_array_equal(plain[i].joints, busy[i].joints)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"textures": ("plaid",)},
        {"draw_order": "front"},
        {"angle_ranges": {"tail": 0.3}},
        {"lengths": {"wing": 3.0}},
        {"rest_pose": np.zeros((3, 2))},
        {"size": (0.9, 0.5)},
        {"image_size": (4, 4)},
    ],
)
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        SyntheticFigures(2, **kwargs)


# ------------------------------------------------------------------------------------------------
# Geometry: joints inside the image, parts drawn where the joints say
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tree", TREES.values(), ids=TREES.keys())
@pytest.mark.parametrize("image_size", [(160, 128), (64, 96)])
def test_figure_inside_the_image(tree, image_size):
    H, W = image_size
    ds = SyntheticFigures(40, seed=5, image_size=image_size, part_tree=tree, clutter=0)
    for ex in ds:
        assert ex.image.shape == (H, W, 3)
        assert np.isfinite(ex.joints).all()
        assert (ex.joints >= 0).all() and (ex.joints[:, 0] <= W - 1).all() and (ex.joints[:, 1] <= H - 1).all()
        extent = ex.joints.max(0) - ex.joints.min(0)
        assert extent.max() > 0.3 * min(H, W)  # a figure, not a speck


def check_drawing(ex: Example, tree: PartTree) -> tuple[int, int]:
    """Check every unoccluded sample point of every part against the part's colour.

    Inside (at 1/4, 1/2 and 3/4 along the axis): the pixel has exactly the part's colour, unless a
    part drawn later covers it. Just outside the long sides: not the part's colour, unless some
    part covers it. Returns the numbers of inside points checked and skipped.
    """
    colours, order = ex.meta["colours"], ex.meta["draw_order"]
    ends, _ = tree.part_ends(ex.joints)
    ratios = [p.width_ratio for p in tree.parts]
    H, W = ex.image.shape[:2]
    checked = skipped = 0
    for rank, k in enumerate(order):
        axis = ends[k, 1] - ends[k, 0]
        normal = np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
        for t in (0.25, 0.5, 0.75):
            q = np.round(ends[k, 0] + t * axis)
            later = [depth_inside(q, ends[m], ratios[m]) for m in order[rank + 1 :]]
            if depth_inside(q, ends[k], ratios[k]) < 1.0 or max(later, default=-9) > -1.5:
                skipped += 1
                continue
            checked += 1
            assert np.array_equal(ex.image[int(q[1]), int(q[0])], colours[k]), (ex.name, tree.names[k], t)
        half = 0.5 * ratios[k] * np.linalg.norm(axis)
        for sign in (-1, 1):
            q = np.round(ends[k, 0] + 0.5 * axis + sign * (half + 2.5) * normal)
            covered = max(depth_inside(q, ends[m], ratios[m]) for m in order)
            if covered < -1.5 and 0 <= q[0] < W and 0 <= q[1] < H:
                assert not np.array_equal(ex.image[int(q[1]), int(q[0])], colours[k]), (ex.name, tree.names[k])
    return checked, skipped


@pytest.mark.parametrize("tree", TREES.values(), ids=TREES.keys())
@pytest.mark.parametrize("draw_order", ["root_first", "random"])
def test_parts_are_drawn_where_the_joints_say(tree, draw_order):
    ds = SyntheticFigures(30, seed=11, part_tree=tree, draw_order=draw_order, **FLAT)
    counts = np.array([check_drawing(ex, tree) for ex in ds]).sum(0)
    assert counts[0] > 0.6 * counts.sum()  # most points are visible, so the check means something


def test_textured_parts_keep_their_colour():
    """With textures and noise the mean colour around a visible part midpoint is still nearest
    its own part colour."""
    tree = PartTree.human10()
    ds = SyntheticFigures(20, seed=4)
    checked = 0
    for ex in ds:
        colours, order = ex.meta["colours"].astype(float), ex.meta["draw_order"]
        ends, _ = tree.part_ends(ex.joints)
        for rank, k in enumerate(order):
            mid = np.round(ends[k].mean(0)).astype(int)
            ratio = tree.parts[k].width_ratio
            patch = np.array([mid + np.array([dx, dy]) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=float)
            if min(depth_inside(q, ends[k], ratio) for q in patch) < 0.7 or any(
                depth_inside(q, ends[m], tree.parts[m].width_ratio) > -1.5 for q in patch for m in order[rank + 1 :]
            ):
                continue
            mean = ex.image[mid[1] - 1 : mid[1] + 2, mid[0] - 1 : mid[0] + 2].reshape(-1, 3).mean(0)
            nearest = np.argmin(np.abs(colours - mean).sum(1))
            assert np.array_equal(colours[nearest], colours[k]), (ex.name, tree.names[k])
            checked += 1
    assert checked > 80


def test_render_figure_draws_the_rectangle():
    """A vertical part from (20, 10) to (20, 50), width 0.25 * 40 = 10: pixels at |x - 20| <= 4 are
    the part, |x - 20| >= 6 the background."""
    tree = PartTree(("a", "b"), [PartSpec("stick", None, ("a",), ("b",), 0.25)], (0, 1))
    joints = np.array([[20.0, 10.0], [20.0, 50.0]])
    image = render_figure(np.zeros((60, 40, 3), np.uint8), joints, tree, np.array([[200, 100, 50]], np.uint8))
    part = (image == [200, 100, 50]).all(-1)
    assert part[12:49, 16:25].all()
    assert not part[:, :14].any() and not part[:, 27:].any()
    assert not part[:8].any() and not part[52:].any()


# ------------------------------------------------------------------------------------------------
# Kinematics
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tree", TREES.values(), ids=TREES.keys())
def test_without_randomness_the_pose_is_the_rest_pose(tree):
    ranges = {name: 0.0 for name in tree.names}
    ds = SyntheticFigures(3, part_tree=tree, tilt=0.0, length_jitter=0.0, angle_ranges=ranges, clutter=0)
    rest = ds._rest
    for ex in ds:
        shape = (ex.joints - ex.joints[0]) / ex.meta["scale"]
        np.testing.assert_allclose(shape, rest - rest[0], atol=1e-9)


def test_human_rest_pose_is_frontal_and_attaches_limbs_at_the_torso_corners():
    rest = np.array([HUMAN_REST_POSE[n] for n in PARSE_JOINTS])
    mirrored = rest[list(PARSE_MIRROR)] * [-1, 1]
    np.testing.assert_allclose(mirrored, rest)
    tree = PartTree.human10()
    ends, _ = tree.part_ends(rest)
    torso_length, half_width = ends[0, 1, 1] - ends[0, 0, 1], 0.5 * 0.6 * 50
    for j in ("left_shoulder", "right_shoulder"):
        x, y = HUMAN_REST_POSE[j]
        assert abs(abs(x) - half_width) < 2 and 0 < y < 0.15 * torso_length
    for j in ("left_hip", "right_hip"):
        assert HUMAN_REST_POSE[j][1] == ends[0, 1, 1]


def test_arms_stay_attached_near_the_torso_top_corners():
    tree = PartTree.human10()
    ds = SyntheticFigures(20, seed=9, clutter=0)
    for ex in ds:
        ends, _ = tree.part_ends(ex.joints)
        axis = ends[0, 1] - ends[0, 0]
        length = np.linalg.norm(axis)
        unit = axis / length
        for j in ("left_shoulder", "right_shoulder"):
            rel = ex.joints[PARSE_JOINTS.index(j)] - ends[0, 0]
            assert 0 < rel @ unit < 0.2 * length
            assert abs(abs(rel @ np.array([-unit[1], unit[0]])) - 0.3 * length) < 0.1 * length


def test_generic_rest_pose_is_mirror_symmetric():
    tree = animal_tree()
    rest = generic_rest_pose(tree)
    np.testing.assert_allclose(rest[list(tree.keypoint_mirror)] * [-1, 1], rest, atol=1e-9)
    ends, _ = tree.part_ends(rest)
    assert (np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1) > 5).all()
    assert ends[1, 1, 1] < 0 < ends[0, 1, 1]  # head up, body down


def test_lengths_set_the_length_ratios():
    tree = animal_tree()
    lengths = {"body": 40.0, "head": 10.0, "left_leg": 30.0, "right_leg": 30.0}
    ds = SyntheticFigures(5, part_tree=tree, lengths=lengths, length_jitter=0.0, clutter=0)
    for ex in ds:
        ends, _ = tree.part_ends(ex.joints)
        got = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1) / ex.meta["scale"]
        np.testing.assert_allclose(got, [40.0, 10.0, 30.0, 30.0], rtol=1e-9)


# ------------------------------------------------------------------------------------------------
# Colours and draw order
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tree", TREES.values(), ids=TREES.keys())
def test_symmetric_parts_share_colours_and_the_others_differ(tree):
    for ex in SyntheticFigures(20, seed=6, part_tree=tree, clutter=0):
        colours, textures = ex.meta["colours"], ex.meta["textures"]
        for k in range(len(tree)):
            for m in range(k + 1, len(tree)):
                mirror = tree.mirror_parts[k] == m
                assert np.array_equal(colours[k], colours[m]) == mirror, (tree.names[k], tree.names[m])
                if mirror:
                    assert textures[k] == textures[m]


@pytest.mark.parametrize("draw_order", ["root_first", "random", "tree"])
def test_draw_orders(draw_order):
    tree = PartTree.human10()
    orders = [ex.meta["draw_order"] for ex in SyntheticFigures(10, draw_order=draw_order, clutter=0)]
    for order in orders:
        assert sorted(order) == list(range(10))
        if draw_order != "random":
            assert order[0] == 0  # the torso at the back
        if draw_order == "tree":
            assert all(order.index(tree.parents[k]) < order.index(k) for k in range(1, 10))
    assert len({tuple(o) for o in orders}) > (1 if draw_order != "tree" else 0)


def test_many_images():
    """Generation is fast enough for tests and small training runs (no timing assertion)."""
    ds = SyntheticFigures(200, seed=123)
    images = np.stack([ex.image for ex in ds])
    assert images.shape == (200, 160, 128, 3)
    assert images.std() > 20  # clutter and figures, not blank images
