"""What a new user meets first: the ``parse`` command's outputs and messages, the Python
parser's warnings for images far from the model's scale, one confidence everywhere, the
pictures' titles, the CI script and the README (the faults of issue 30, each test naming its own)."""

from __future__ import annotations

import gc
import inspect
import json
import logging
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.cli import parse_main
from torchparse.cli.common import ONEDNN_KERNELS
from torchparse.cli.parse import output_stems
from torchparse.core import native
from torchparse.core.distribution import CONFIDENCE_WINDOW, part_confidence
from torchparse.data import SyntheticFigures
from torchparse.evaluation.calibration import load_calibration
from torchparse.evaluation.viz import parse_figure
from torchparse.parsing.pretrained import pretrained_path
from torchparse.testing import toy_parser

REPO = Path(__file__).resolve().parents[1]
FAST = ["--samples", "0", "--iterations", "0", "--pretrained", "parse"]


def _write(path: Path, image: np.ndarray) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image[:, :, ::-1])
    return str(path)


def _figure(size: tuple[int, int] = (150, 120), seed: int = 0) -> np.ndarray:
    return SyntheticFigures(1, seed=seed, image_size=size)[0].image


def test_images_sharing_a_name_get_outputs_of_their_own_and_the_json_names_the_path(tmp_path, capsys):
    """Fault 1: ``a/x.png b/x.jpg c/im1500.jpg d/im1500.jpg`` wrote two result pairs and said
    "parsed 4 of 4"; the JSON's ``image`` held the base name only."""
    given = [
        _write(tmp_path / folder / name, _figure(seed=k))
        for k, (folder, name) in enumerate([("a", "x.png"), ("b", "x.jpg"), ("c", "im1500.jpg"), ("d", "im1500.jpg")])
    ]
    out = tmp_path / "out"
    assert parse_main([*given, "--out", str(out), *FAST]) == 0
    records = sorted(out.glob("*.json"))
    assert len(records) == 4 and len(list(out.glob("*_parse.png"))) == 4
    assert sorted(json.loads(r.read_text())["image"] for r in records) == sorted(given)
    assert {r.stem for r in records} == {"a_x", "b_x", "c_im1500", "d_im1500"}
    assert "parsed 4 of 4 images" in capsys.readouterr().out


@pytest.mark.parametrize(
    "mode",
    [[], ["--max-people", "2"], ["--scale-search", "on", "--heights", "0.6", "1.0"]],
    ids=["one-figure", "people", "scale-search"],
)
@pytest.mark.parametrize("flag", ["--no-picture", "--json-only"])
def test_no_picture_writes_the_same_json_alone(tmp_path, capsys, flag, mode):
    """For pipelines: ``--no-picture`` (alias ``--json-only``) writes no picture and the very JSON
    that a run with the picture (and its samples) writes."""
    given = [_write(tmp_path / "x.png", _figure()), _write(tmp_path / "y.png", _figure(seed=1))]
    options = ["--iterations", "0", "--pretrained", "parse", "--samples", "2", *mode]
    assert parse_main([*given, "--out", str(tmp_path / "both"), *options]) == 0
    assert "(2 JSON and picture pairs)" in capsys.readouterr().out
    assert parse_main([*given, "--out", str(tmp_path / "json"), *options, flag]) == 0
    assert "(2 JSON files)" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "json").iterdir()) == ["x.json", "y.json"]
    for name in ("x.json", "y.json"):
        assert (tmp_path / "json" / name).read_text() == (tmp_path / "both" / name).read_text()


def test_output_names_are_distinct_and_plain_where_nothing_clashes():
    """Fault 1: the names of the outputs, one per image, never two alike."""
    assert output_stems(["photos/one.jpg", "two.png"]) == ["one", "two"]
    assert output_stems(["a/x.png", "b/x.jpg"]) == ["a_x", "b_x"]
    assert output_stems(["p/a/x.png", "q/a/X.png"]) == ["p_a_x", "q_a_X"]  # not minding case
    assert output_stems(["x.jpg", "x.png", "x.jpg"]) == ["x", "x-2", "x-3"]
    assert output_stems(["/data/a/x.png", "/data/b/x.png", "/y.png"]) == ["a_x", "b_x", "y"]


def test_a_tiny_image_is_refused_with_its_index_path_size_and_the_models_scale(tmp_path, caplog):
    """Fault 3: a 20 x 20 image was refused as "image 0 is 20 x 20 ... resize it to the scale the
    model was trained at", naming neither which image nor which scale."""
    parser = tp.pretrained("parse")
    tiny = np.zeros((20, 20, 3), np.uint8)
    with pytest.raises(ValueError) as refused:
        parser([_figure(), tiny])
    message = str(refused.value)
    assert message.startswith("image 1 is 20 x 20 pixels")
    assert f"trained on people about {parser.figure_height:.0f} pixels tall" in message
    longest, widest = (max(d) for d in zip(*parser.edge_model.geometry.part_sizes, strict=True))
    assert f"at least {longest} pixels on the longer side and {widest} on the shorter" in message

    good, bad = _write(tmp_path / "good.png", _figure()), _write(tmp_path / "tiny.png", tiny)
    with caplog.at_level(logging.ERROR):
        assert parse_main([good, bad, "--out", str(tmp_path / "out"), *FAST]) == 1
    line = next(r.getMessage() for r in caplog.records if "tiny.png" in r.getMessage())
    assert line.startswith(f"skipped {bad}: image 2 of 2 is 20 x 20 pixels")
    assert f"about {parser.figure_height:.0f} pixels tall" in line


def test_a_small_image_with_joints_outside_it_is_parsed_with_warnings(tmp_path, caplog):
    """Fault 3: a 50 x 50 image was parsed with 4 of 14 joints outside the picture, no warning.
    The joints stay where the model put them (not clamped); the Python parser warns that the
    image is small for the model, the command names the joints outside the picture."""
    image = _figure((50, 50))
    parser = tp.pretrained("people")
    with caplog.at_level(logging.WARNING, logger="torchparse"):
        joints = parser([image], iterations=0)[-1].joints[0]
    assert any("image 0 is 50 x 50 pixels" in r.getMessage() and "outside" in r.getMessage() for r in caplog.records)
    outside = ~((joints >= -0.5) & (joints <= 49.5)).all(1)
    assert outside.any(), "the case needs joints outside the picture"

    caplog.clear()
    path = _write(tmp_path / "small.png", image)
    with caplog.at_level(logging.WARNING):
        assert parse_main([path, "--out", str(tmp_path / "out"), "--samples", "0", "--iterations", "0"]) == 0
    warned = [r.getMessage() for r in caplog.records if "joints lie outside" in r.getMessage()]
    assert len(warned) == 1 and warned[0].startswith(f"{path}: {int(outside.sum())} of 14 joints lie outside")
    record = json.loads((tmp_path / "out" / "small.json").read_text())
    kept = np.array([record["joints"][name] for name in parser.edge_model.tree.keypoints])
    np.testing.assert_allclose(kept, joints, atol=1e-6)  # not clamped


def test_a_photo_far_larger_than_the_model_warns_and_names_the_scale_search(caplog):
    """Fault 2: ``parser([image])`` on a 4000 x 3000 photo returned its joints in a clump without
    a word; the command searches scales. (The toy parser's people are 10 pixels tall, so that a
    photo 4 times that is cheap.)"""
    parser = toy_parser()
    assert parser.figure_height == 10.0
    with caplog.at_level(logging.WARNING, logger="torchparse"):
        parser([np.zeros((24, 20, 3), np.uint8)])
    assert not caplog.records  # in the model's range: nothing said
    with caplog.at_level(logging.WARNING, logger="torchparse"):
        parser([np.zeros((24, 20, 3), np.uint8), np.zeros((48, 30, 3), np.uint8)])
    (record,) = caplog.records
    assert record.getMessage().startswith("image 1 is 48 x 30 pixels") and "ScaleSearch" in record.getMessage()
    assert "python -m torchparse parse" in record.getMessage()


@pytest.mark.parametrize("name", tp.PRETRAINED)
def test_in_range_photos_are_parsed_without_a_warning(name, caplog):
    """Fault 2 and 3: the warnings stay silent on photos of the shipped models' own scale (PARSE's
    photos are 93 to 524 pixels tall)."""
    parser = tp.pretrained(name)
    with caplog.at_level(logging.WARNING, logger="torchparse.parsing"):
        for size in ((100, 75), (300, 200), (520, 400)):
            parser.check_size(size)
            parser._warn_off_scale([size])
    assert not caplog.records


def test_the_python_confidence_and_the_jsons_are_one_thing(tmp_path):
    """Fault 4: ``distribution.confidence()`` defaulted to another window than the JSON's
    ``confidence`` (0.30 against 0.57 for the same part). The JSON's per-part confidence is the
    calibrated probability that the stick is right, which Python gives as
    ``Calibration.confidence``; every window confidence in Python has one default window."""
    for function in (part_confidence, tp.PoseDistribution.confidence):
        assert inspect.signature(function).parameters["radius"].default == CONFIDENCE_WINDOW[0]
        assert inspect.signature(function).parameters["orientation_radius"].default == CONFIDENCE_WINDOW[1]
    image = _figure()
    path = _write(tmp_path / "photo.png", image)
    assert parse_main([path, "--out", str(tmp_path / "out"), "--samples", "0", "--iterations", "0"]) == 0
    record = json.loads((tmp_path / "out" / "photo.json").read_text())
    from_json = np.array([part["confidence"] for part in record["parts"]])
    final = tp.pretrained("people")([image], iterations=0)[-1]
    calibration = load_calibration(pretrained_path("people"))
    python = calibration.confidence(final, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(python.parts[0], from_json, atol=1e-6, rtol=0)
    assert record["mean_confidence"] == pytest.approx(float(python.expected[0]), abs=1e-6)
    assert record["person_confidence"] == pytest.approx(float(python.person[0]), abs=1e-6)


def test_panel_titles_stay_within_their_panels_on_a_narrow_photo():
    """Fault 6: titles overlapped on narrow photos ("MAP pose (faint: un3 samples")."""
    image, maps = np.zeros((200, 30, 3), np.uint8), np.zeros((2, 200, 30))
    best = np.array([[[15.0, 5.0], [15.0, 20.0]], [[15.0, 20.0], [25.0, 30.0]]])
    figure = parse_figure(image, maps, best, samples=best[None].repeat(3, 0), confidence=[0.5, 0.5], scale=2.0)
    width, gap = 60, 8
    band = figure[: np.flatnonzero((figure[:, 0] < 50).all(1))[0]]  # the rows above the (black) panels
    assert band.shape[0] > 0
    for k in range(4):
        x0 = k * (width + gap)
        assert (band[:, x0 : x0 + width] < 128).any(), f"panel {k} lost its title"
        if k < 3:
            assert (band[:, x0 + width : x0 + width + gap] == 255).all(), f"panel {k}'s title runs into the next"


def test_the_progress_bar_is_drawn_only_on_a_terminal_or_when_asked(tmp_path, capsys):
    """Fault 7: the progress bar was drawn into log files, warnings in its middle."""
    path = _write(tmp_path / "photo.png", _figure())
    assert parse_main([path, "--out", str(tmp_path / "out"), *FAST]) == 0
    err = capsys.readouterr().err  # not a terminal
    assert "parsing:" not in err and "\r" not in err
    assert parse_main([path, "--out", str(tmp_path / "out"), *FAST, "--progress"]) == 0
    assert "parsing:" in capsys.readouterr().err


def test_the_first_build_of_the_native_operator_is_announced_before_it_starts(tmp_path, monkeypatch, caplog):
    """Fault 8: the first ``parse`` compiled the C++ operator for 20-27 s with the bar at 0 % and
    no message. (The build is stood in for: it records what was logged before it began.)"""
    from torch.utils import cpp_extension

    said_before = []

    def build(**options):
        said_before.append(caplog.text)
        raise RuntimeError("no compiler here")

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))  # an empty cache: a first run
    monkeypatch.delenv("TORCHPARSE_NATIVE", raising=False)
    monkeypatch.setattr(native, "_registered", lambda: False)
    monkeypatch.setattr(cpp_extension, "load", build)
    native._loaded.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="torchparse.core.native"):
            assert native.available() is False
    finally:
        native._loaded.cache_clear()  # the real operator again for the tests that follow
    assert said_before and "compiling the native operator" in said_before[0] and "about 20 s" in said_before[0]

    caplog.clear()
    monkeypatch.setattr(native, "_built", lambda name, root: True)  # built before: nothing to announce
    try:
        with caplog.at_level(logging.INFO, logger="torchparse.core.native"):
            native.available()
    finally:
        native._loaded.cache_clear()
    assert "compiling" not in caplog.text


def test_ci_builds_its_own_environment_and_leaves_the_users_venv_alone():
    """Fault 9: ``bash .ci/run`` began by deleting ``.venv``, the user's own environment."""
    script = (REPO / ".ci" / "run").read_text()
    code = [line.split("#")[0] for line in script.splitlines()]
    removals = [line for line in code if re.search(r"\brm\b", line)]
    assert removals and all(".venv" not in line for line in removals), removals
    assert not any(re.search(r"(^|[\s\"'])\.venv/", line) for line in code), "CI runs the user's .venv"
    assert ".ci/venv" in script and "pytest -q" in script and "build --strict" in script
    assert "/.ci/venv/" in (REPO / ".gitignore").read_text().splitlines()


def test_the_readme_lists_the_joints_in_order_and_says_how_many_people():
    """Fault 12: the README never listed the 14 joints and their order, nor said one person per
    photo; ``PARSE_JOINTS`` was not exported at the top level."""
    assert tp.PARSE_JOINTS == tp.core.skeleton.PARSE_JOINTS and len(tp.PARSE_JOINTS) == 14
    readme = (REPO / "README.md").read_text()
    listed = re.findall(r"`(\d+)` (\w+)", readme)
    assert [(int(i), name) for i, name in listed] == list(enumerate(tp.PARSE_JOINTS))
    assert "one person per photo" in " ".join(readme.split())
    assert "tp.PARSE_JOINTS" in readme


def _tensors() -> int:
    return sum(1 for o in gc.get_objects() if issubclass(type(o), torch.Tensor))


def test_a_long_run_keeps_nothing_per_photo(tmp_path, monkeypatch):
    """Fault 11: memory grew with the number of photos in one ``parse`` process. Over photos of
    many sizes, what the process holds after each photo (tensors, cache slots, remembered log
    lines) must stop growing after the first few, and the freed heap is kept in bounds."""
    from torchparse.cli import parse as command
    from torchparse.cli.common import _ProgressBarHandler

    sizes = [(120 + 7 * k, 100 + 5 * k) for k in range(12)]
    given = [_write(tmp_path / "in" / f"p{k:02d}.png", _figure(size, seed=k)) for k, size in enumerate(sizes)]
    held, limits = [], []
    parse_photo = command._parse_and_write
    real_limit = command.FreedMemoryLimit

    def counted(run, *args, **kwargs):
        parse_photo(run, *args, **kwargs)
        gc.collect()
        slots = sum(len(m.cache) for m in run.search.modules() if hasattr(m, "cache"))
        held.append((_tensors(), slots))

    def recorded(*args, **kwargs):
        limits.append(real_limit(*args, **kwargs))
        return limits[-1]

    monkeypatch.setattr(command, "_parse_and_write", counted)
    monkeypatch.setattr(command, "FreedMemoryLimit", recorded)
    monkeypatch.delenv("ONEDNN_PRIMITIVE_CACHE_CAPACITY", raising=False)
    assert parse_main([*given, "--out", str(tmp_path / "out"), "--samples", "1", "--pretrained", "parse"]) == 0
    assert len(held) == len(sizes)
    assert held[3:] == [held[3]] * (len(sizes) - 3), held  # the same tensors and cache slots after each
    (limit,) = limits
    assert limit.largest == sizes[-1][0] * sizes[-1][1] and limit.releases >= 1  # the last photo was the largest
    assert os.environ["ONEDNN_PRIMITIVE_CACHE_CAPACITY"] == str(ONEDNN_KERNELS)  # not a kernel per photo size

    handler = _ProgressBarHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    for k in range(3 * handler.REMEMBERED):  # one warning a photo, each naming its photo
        handler.emit(logging.LogRecord("t", logging.WARNING, __file__, 0, f"photo {k}: low confidence", None, None))
    assert len(handler._said) == handler.REMEMBERED


def test_the_freed_heap_is_released_when_it_outgrows_the_largest_photo():
    """Fault 11: a process's resident size may not grow with the photos it has parsed: the freed
    heap goes back to the system whenever the resident size exceeds the largest photo's by more
    than the margin (here a stand-in process whose heap fragments by 3 MB a photo)."""
    from torchparse.allocator import FreedMemoryLimit

    state = {"resident": 100.0}

    def release():
        state["resident"] = 100.0

    limit = FreedMemoryLimit(0.25, resident=lambda: state["resident"], release=release)
    peak = 0.0
    for k in range(1000):
        pixels = 500 if k == 0 else 300  # the largest photo first
        with limit.photo(pixels):
            state["resident"] += 400.0 if k == 0 else 3.0  # the largest photo's maps, then fragmentation
            peak = max(peak, state["resident"])
    assert limit.limit == 500 * 1.25 and peak <= limit.limit + 3.0
    assert 5 <= limit.releases <= 30  # once in about 40 photos, not after each
