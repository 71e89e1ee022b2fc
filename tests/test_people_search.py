"""Every person of a photo over scales (ScaleSearch.people) and the parse command's people, on the
toy parser whose filters score the edges under each part, so that bright bars are figures."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.parsing.people import box_containment, box_overlap
from torchparse.testing import toy_parser


def two_bars() -> np.ndarray:
    photo = np.zeros((40, 60, 3), np.uint8)
    photo[10:21, 10:14] = photo[16:27, 40:44] = 255  # two figures' worth of edges, apart
    return photo


@pytest.fixture(scope="module")
def search() -> tp.ScaleSearch:
    return tp.ScaleSearch(toy_parser(filters=1.0))


def test_two_separated_figures_are_both_found_each_in_its_own_region(search):
    people = search.people(two_bars(), person_height=10.0, threshold=10.0, iterations=0)
    assert len(people) == 2
    assert [p.score for p in people] == sorted((p.score for p in people), reverse=True)
    centres = sorted((p.box[0] + p.box[2]) / 2 for p in people)
    assert 9 <= centres[0] <= 15 and 39 <= centres[1] <= 45  # one on each bar
    for p in people:
        x0, y0, x1, y1 = p.region
        assert 0 <= x0 < x1 <= 60 and 0 <= y0 < y1 <= 40 and (x1 - x0) < 60  # a region, not the photo
        # the person's values in the photo's pixels: its parse's, shifted by the region's corner
        assert np.array_equal(p.joints, p.parse.joints[0] + [x0, y0])
        assert np.array_equal(p.axes, p.parse.axes[0] + [x0, y0])
        inside = (p.joints >= p.region[:2] - 0.5) & (p.joints <= p.region[2:] - 0.5)
        assert inside.all()
        assert p.confidence.shape == (2,) and p.person_height == 10.0
    assert box_overlap(people[0].box, people[1].box) == 0.0


def test_detections_are_on_one_footing_and_suppressed_across_scales(search):
    photo = two_bars()
    heights = search._detections(photo, None, -np.inf, 64)[2]
    assert set(heights.tolist()) == set(search.person_heights(photo.shape[:2]))
    people = search.people(photo, threshold=-np.inf, iterations=0, overlap=0.5, containment=0.8)
    for i, p in enumerate(people):
        for q in people[:i]:
            assert box_overlap(p.box, q.box) <= 0.5 and box_containment(p.box, q.box) <= 0.8
    # the same figure scores the same whatever the photo's size around it (one scale)
    wider = np.zeros((40, 90, 3), np.uint8)
    wider[:, :60] = photo
    own = search._detections(photo, 10.0, -np.inf, 64)[0].max()
    assert search._detections(wider, 10.0, -np.inf, 64)[0].max() == pytest.approx(own)


def test_a_person_inside_a_better_box_is_dropped_by_containment_alone(search):
    everyone = search.people(two_bars(), person_height=10.0, threshold=-np.inf, iterations=0, containment=1.0)
    inside = [
        (i, j)
        for i, p in enumerate(everyone)
        for j, q in enumerate(everyone[:i])
        if box_containment(p.box, q.box) > 0.8 and box_overlap(p.box, q.box) <= 0.5
    ]
    assert inside, "the toy photo has partial figures inside better ones"
    kept = search.people(two_bars(), person_height=10.0, threshold=-np.inf, iterations=0, containment=0.8)
    for i, p in enumerate(kept):
        assert all(box_containment(p.box, q.box) <= 0.8 for q in kept[:i])
    assert len(kept) < len(everyone)


@pytest.mark.parametrize("person_height", [10.0, None])
def test_one_person_is_the_single_person_search(search, person_height):
    photo = two_bars()
    (one,) = search.people(photo, 1, person_height=person_height, entropy=True)
    alone = search(photo, person_height, entropy=True)
    assert np.array_equal(one.joints, alone.joints[0]) and np.array_equal(one.axes, alone.axes[0])
    assert torch.equal(torch.as_tensor(one.confidence), alone.confidence[0])
    assert one.entropy == pytest.approx(float(alone.entropy[0]))
    assert one.region.tolist() == [0, 0, 60, 40]
    assert one.score == pytest.approx(tp.ScaleSearch.figure_score(alone, photo.shape[:2]))


def test_at_most_max_people(search):
    counts = [len(search.people(two_bars(), n, person_height=10.0, threshold=-np.inf, iterations=0)) for n in (2, 3)]
    assert counts == [2, 3]


@pytest.mark.parametrize(
    "options, message",
    [
        ({"max_people": 0}, "max_people must be a positive int"),
        ({"overlap": 2.0}, r"overlap must lie in \[0, 1\]"),
        ({"containment": -1.0}, r"containment must lie in \[0, 1\]"),
        ({"region_margin": -0.5}, "region_margin must be >= 0"),
    ],
)
def test_bad_settings_are_refused(search, options, message):
    with pytest.raises(ValueError, match=message):
        search.people(two_bars(), person_height=10.0, **options)


@pytest.fixture(scope="module")
def toy_checkpoint(tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("toy")
    torch.save(toy_parser(filters=1.0).checkpoint(), folder / "model.pt")
    cv2.imwrite(str(folder / "bars.png"), two_bars()[..., ::-1])
    return str(folder)


def run_parse(folder: str, out: str, *options: str) -> dict:
    from torchparse.cli import parse_main

    assert parse_main([f"{folder}/bars.png", "--out", out, "--checkpoint", f"{folder}/model.pt", *options]) == 0
    return json.loads((Path(out) / "bars.json").read_text())


def test_the_parse_command_writes_every_person(toy_checkpoint, tmp_path):
    record = run_parse(toy_checkpoint, str(tmp_path), "--person-height", "10", "--max-people", "3", "--min-score", "0")
    assert sorted(record) == ["convention", "image", "people", "uncertainty"]  # no single-figure fields
    people = record["people"]
    assert len(people) == 3
    assert [p["score"] for p in people] == sorted((p["score"] for p in people), reverse=True)
    for person in people:
        x0, y0, x1, y1 = person["box"]
        assert x0 <= x1 and y0 <= y1
        assert sorted(person["joints"]) == ["a", "b", "c"] and sorted(person["confidence"]) == ["body", "tail"]
        assert all(0 <= c <= 1 for c in person["confidence"].values()) and person["entropy"] >= 0
        assert [part["name"] for part in person["parts"]] == ["body", "tail"]
        assert person["person_height"] == 10.0
    assert (tmp_path / "bars_parse.png").exists()


@pytest.mark.parametrize("value", ["0", "-2", "some"])
def test_a_bad_max_people_is_refused_before_any_image_is_read(tmp_path, capsys, value):
    from torchparse.cli import parse_main

    with pytest.raises(SystemExit) as stop:
        parse_main([str(tmp_path / "none.png"), "--out", str(tmp_path), "--max-people", value])
    assert stop.value.code == 2
    assert "argument --max-people: must be" in capsys.readouterr().err


def test_a_photo_without_people_has_an_empty_list_and_a_picture(toy_checkpoint, tmp_path):
    record = run_parse(toy_checkpoint, str(tmp_path), "--max-people", "all", "--min-score", "1000")
    assert record["people"] == [] and (tmp_path / "bars_parse.png").exists()


def test_the_picture_outlines_each_person_in_the_pose_panel_only():
    from torchparse.evaluation.viz import parse_figure

    image, maps = np.zeros((40, 30, 3), np.uint8), np.zeros((2, 40, 30))
    best = np.array([[[8.0, 5.0], [8.0, 15.0]], [[8.0, 15.0], [8.0, 20.0]]])
    poses = np.stack([best, best + np.array([14.0, 10.0])])
    boxes = np.array([[5.0, 3.0, 11.0, 22.0], [19.0, 13.0, 25.0, 32.0]])
    plain = parse_figure(image, maps, poses, scale=1.0).astype(int)
    outlined = parse_figure(image, maps, poses, scale=1.0, boxes=boxes).astype(int)
    changed = np.flatnonzero((plain != outlined).any((0, 2)))
    assert changed.size and changed.min() >= 2 * (30 + 4) and changed.max() < 3 * 30 + 2 * 4  # the third panel
    with pytest.raises(ValueError, match=r"boxes must be \(P, 4\)"):
        parse_figure(image, maps, poses, boxes=boxes[:1])


@pytest.mark.parametrize("scale_search", [["--scale-search", "off"], ["--person-height", "10"], []])
def test_one_person_is_the_single_person_record(toy_checkpoint, tmp_path, scale_search):
    record = run_parse(toy_checkpoint, str(tmp_path), "--max-people", "1", *scale_search)
    assert "parts" in record and "entropy" in record and len(record["people"]) == 1
    (person,) = record["people"]
    assert person["joints"] == record["joints"]
    assert person["parts"] == [{k: v for k, v in part.items() if k != "state"} for part in record["parts"]]
    assert person["entropy"] == record["entropy"]
    # the single figure is the single-person path's: the parser's (own scale) or the search's
    parser = toy_parser(filters=1.0)
    if scale_search == ["--scale-search", "off"]:
        joints = parser([two_bars()])[-1].joints[0]
    else:  # the photo is taller than 2.5 figures: searched by default
        joints = tp.ScaleSearch(parser)(two_bars(), 10.0 if scale_search else None).joints[0]
    assert np.allclose([record["joints"][k] for k in ("a", "b", "c")], joints)
