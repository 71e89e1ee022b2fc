"""The shipped PARSE pipeline and the ``parse`` command."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.cli import parse_main
from torchparse.data import SyntheticFigures

PARSE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "PARSE"


def _image() -> np.ndarray:
    if (PARSE / "im0101.jpg").exists():
        return cv2.imread(str(PARSE / "im0101.jpg"))[:, :, ::-1].copy()
    return SyntheticFigures(1, seed=0, image_size=(150, 120))[0].image  # still a valid RGB image


@pytest.fixture(scope="module", params=tp.PRETRAINED)
def parser(request):
    return tp.pretrained(request.param)


def test_people_is_the_default_and_parse_the_papers_model():
    assert tp.PRETRAINED == ("people", "parse")
    people, paper = tp.pretrained(), tp.pretrained("parse")
    assert isinstance(people.edge_model.features, tp.ConvFeatures) and people.features.kind == "rgb"
    assert paper.edge_model.features is None and paper.features.kind == "edges"
    # the people model's parse, chosen on validation: the edge model, its mirror averaged, limbs apart
    assert people.iterations == 0 and people.mirror_test and people.repulsion is not None


def test_the_pretrained_model_loads_and_parses_an_image(parser):
    assert isinstance(parser, tp.IterativeParser)
    assert parser.edge_model.tree.keypoints == tp.PartTree.human10().keypoints
    image = _image()
    # the edge parse and a colour re-parse, whatever the model's default number of re-parses
    results = parser([image], iterations=1, num_samples=3, generator=torch.Generator().manual_seed(0))
    assert len(results) == 2
    for r in results:
        torch.testing.assert_close(r.marginals.sum((2, 3, 4)), torch.ones(1, 10), rtol=1e-4, atol=1e-4)
        assert bool(torch.isfinite(r.log_partition).all())
        assert r.parse_maps.shape == (1, 10, *image.shape[:2])
        # every part's anchor lies in the image, so a joint is at most a part's length outside it
        reach = max(length for length, _ in parser.edge_model.geometry.part_sizes)
        joints = r.map_joints[0]
        assert ((joints >= -reach) & (joints <= np.array(image.shape[1::-1]) + reach)).all(), joints
    with pytest.raises(ValueError, match="no pretrained model"):
        tp.pretrained("nonsense")


def test_the_parse_command_writes_a_picture_and_json_per_image(tmp_path):
    image = _image()
    first = tmp_path / "first.png"
    cv2.imwrite(str(first), image[:, :, ::-1])
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    out = tmp_path / "out"
    assert (
        parse_main(
            [
                str(first),
                str(out / "missing.jpg"),
                str(broken),
                "--out",
                str(out),
                "--samples",
                "2",
                "--max-people",
                "1",
            ]
        )
        == 1
    )
    picture = cv2.imread(str(out / "first_parse.png"))
    assert picture is not None and picture.shape[1] > 3 * image.shape[1]
    record = json.loads((out / "first.json").read_text())
    assert record["image"] == str(first) and len(record["joints"]) == 14 and len(record["parts"]) == 10
    assert len(record["log_partition"]) == record["iterations"] + 1
    assert not (out / "missing.json").exists() and not (out / "broken.json").exists()
    assert parse_main([str(first), "--out", str(out), "--iterations", "0", "--samples", "0", "--max-people", "1"]) == 0
    assert json.loads((out / "first.json").read_text())["iterations"] == 0
