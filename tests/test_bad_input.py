"""Users' image files: what can be read is converted (and said so), what cannot is a clear error,
and a batch run skips the bad files, processes the others and says so in its exit status."""

from __future__ import annotations

import json
import logging
import re

import cv2
import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.cli import parse_main
from torchparse.data import ImageFiles, ImageReadError, image_paths, read_rgb


def _write(path, image):
    assert cv2.imwrite(str(path), image)
    return path


@pytest.fixture
def colour_image():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (90, 70, 3), dtype=np.uint8)


def test_rgb_comes_back_in_rgb_order(tmp_path, colour_image):
    path = _write(tmp_path / "a.png", colour_image)  # OpenCV writes BGR
    np.testing.assert_array_equal(read_rgb(path), colour_image[:, :, ::-1])


def test_grayscale_rgba_and_16_bit_images_are_converted_and_said_so(tmp_path, colour_image, caplog):
    gray = _write(tmp_path / "gray.png", colour_image[:, :, 0])
    rgba = _write(tmp_path / "rgba.png", np.dstack([colour_image, np.full((90, 70), 128, np.uint8)]))
    deep = _write(tmp_path / "deep.png", colour_image.astype(np.uint16) * 257)
    with caplog.at_level(logging.WARNING):
        g, a, d = read_rgb(gray), read_rgb(rgba), read_rgb(deep)
    assert g.shape == a.shape == d.shape == (90, 70, 3) and g.dtype == a.dtype == d.dtype == np.uint8
    np.testing.assert_array_equal(g[:, :, 0], colour_image[:, :, 0])
    np.testing.assert_array_equal(g[:, :, 1], g[:, :, 2])
    np.testing.assert_array_equal(a, colour_image[:, :, ::-1])
    np.testing.assert_array_equal(d, colour_image[:, :, ::-1])
    text = caplog.text
    assert "grayscale" in text and "alpha" in text and "16-bit" in text and "gray.png" in text


def test_missing_truncated_empty_and_non_image_files_are_named_errors(tmp_path, colour_image):
    with pytest.raises(FileNotFoundError, match=r"not found.*nothing\.jpg"):
        read_rgb(tmp_path / "nothing.jpg")
    with pytest.raises(FileNotFoundError, match="folder"):
        read_rgb(tmp_path)
    _, data = cv2.imencode(".jpg", colour_image)
    (tmp_path / "cut.jpg").write_bytes(data.tobytes()[: len(data) // 2])
    with pytest.raises(ImageReadError, match=r"cut\.jpg: truncated JPEG"):
        read_rgb(tmp_path / "cut.jpg")
    _, data = cv2.imencode(".png", colour_image)
    (tmp_path / "cut.png").write_bytes(data.tobytes()[: len(data) // 2])
    with pytest.raises(ImageReadError, match="truncated PNG"):
        read_rgb(tmp_path / "cut.png")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty"):
        read_rgb(tmp_path / "empty.jpg")
    (tmp_path / "notes.jpg").write_text("not an image at all")
    with pytest.raises(ImageReadError, match=r"notes\.jpg: not an image"):
        read_rgb(tmp_path / "notes.jpg")


def test_folders_expand_to_their_images_and_an_empty_folder_is_an_error(tmp_path, colour_image):
    _write(tmp_path / "b.png", colour_image)
    _write(tmp_path / "a.jpg", colour_image)
    (tmp_path / "readme.txt").write_text("x")
    assert [p.name for p in image_paths([tmp_path])] == ["a.jpg", "b.png"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no image files.*empty"):
        image_paths([tmp_path / "empty"])


def test_image_files_pass_failures_on_as_values(tmp_path, colour_image):
    files = ImageFiles([_write(tmp_path / "a.png", colour_image), tmp_path / "gone.png"])
    path, image, error = files[0]
    assert image.shape == (90, 70, 3) and error is None
    path, image, error = files[1]
    assert image is None and "gone.png" in error and path.endswith("gone.png")


def test_the_parser_refuses_images_it_cannot_use():
    parser = tp.pretrained("parse")
    with pytest.raises(ValueError, match="image 0 is 20 x 30 pixels, smaller than the model's parts"):
        parser([np.zeros((20, 30, 3), np.uint8)])
    with pytest.raises(ValueError, match="uint8"):
        parser([np.zeros((100, 100, 3), np.float32)])
    with pytest.raises(ValueError, match=r"RGB \(H, W, 3\)"):
        parser([np.zeros((100, 100), np.uint8)])


def test_a_batch_run_skips_bad_images_reports_them_and_parses_the_rest(tmp_path, capsys, caplog):
    from torchparse.data.synthetic import SyntheticFigures

    images = tmp_path / "images"
    images.mkdir()
    figure = SyntheticFigures(1, image_size=(120, 100), seed=3)[0].image
    _write(images / "good.png", figure[:, :, ::-1])
    _write(images / "gray.png", figure[:, :, 0])
    (images / "broken.jpg").write_text("garbage")
    _write(images / "tiny.png", figure[:10, :10])
    out = tmp_path / "out"
    args = [str(images), str(tmp_path / "missing.png"), "--out", str(out), "--samples", "1", "--iterations", "1"]
    with caplog.at_level(logging.ERROR):
        status = parse_main([*args, "--workers", "2"])
    assert status == 1
    assert sorted(p.name for p in out.iterdir()) == ["good.json", "good_parse.png", "gray.json", "gray_parse.png"]
    assert json.loads((out / "good.json").read_text())["image"] == str(images / "good.png")  # the path as given
    for name in ("broken.jpg", "tiny.png", "missing.png"):
        assert name in caplog.text
    assert "smaller than the model's parts" in caplog.text
    assert "parsed 2 of 5 images" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no image files"):
        (tmp_path / "none").mkdir()
        parse_main([str(tmp_path / "none"), "--out", str(out)])


# -- checkpoints -----------------------------------------------------------------------------------


class _Payload:
    """Any Python object: unpickling it could run code."""


@pytest.fixture
def saved_model(tmp_path):
    from torchparse.learning.learn import save_checkpoint

    parser = tp.pretrained("parse")
    path = tmp_path / "model.pt"
    save_checkpoint(path, parser.checkpoint())
    return path


def test_a_saved_pipeline_loads_and_says_its_format(saved_model):
    import torch

    from torchparse.learning.learn import CHECKPOINT_FORMAT, load_checkpoint

    model, saved = load_checkpoint(saved_model)
    assert isinstance(model, tp.RegionModel) and saved["format"] == CHECKPOINT_FORMAT
    assert torch.load(saved_model, weights_only=True)["format"] == CHECKPOINT_FORMAT


def test_a_saved_pipeline_loads_as_the_parser_it_was(saved_model):
    import torch

    loaded, shipped = tp.load_parser(saved_model), tp.pretrained("parse")
    assert loaded.iterations == shipped.iterations and loaded.features.to_dict() == shipped.features.to_dict()
    assert loaded.edge_model is loaded.region_model.edge_model
    mine, theirs = loaded.region_model.state_dict(), shipped.region_model.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


def test_an_edge_checkpoint_is_not_a_parser(tmp_path):
    from torchparse.learning.learn import save_checkpoint

    edge = tp.pretrained("parse").edge_model
    path = tmp_path / "edge.pt"
    save_checkpoint(path, {"model_config": edge.config(), "state_dict": edge.state_dict()})
    with pytest.raises(ValueError, match="edge model only"):
        tp.load_parser(path)


def test_bad_checkpoints_are_refused_with_the_reason(saved_model, tmp_path):
    import torch

    from torchparse.learning.learn import load_checkpoint

    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "none.pt")
    data = saved_model.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or not a torch checkpoint"):
        load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(ValueError, match="truncated or not a torch checkpoint"):
        load_checkpoint(tmp_path / "text.pt")
    saved = torch.load(saved_model, weights_only=True)
    torch.save({**saved, "extra": _Payload()}, tmp_path / "pickled.pt")
    with pytest.raises(ValueError, match=r"refusing .*pickled Python objects.*weights_only=True"):
        load_checkpoint(tmp_path / "pickled.pt")
    torch.save({**saved, "format": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="newer torchparse"):
        load_checkpoint(tmp_path / "future.pt")
    torch.save({"state_dict": saved["state_dict"]}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a torchparse checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    # the weights of one skeleton under the settings of another
    edge = tp.PoseModel(tp.PartTree.human10(), tp.fit_geometry(tp.PartTree.human10(), _joints(), None, 6, 4), 6, 4)
    torch.save({"model_config": edge.config(), "state_dict": saved["state_dict"]}, tmp_path / "mixed.pt")
    with pytest.raises(ValueError, match="weights do not fit"):
        load_checkpoint(tmp_path / "mixed.pt")


def _joints():
    from torchparse.data.synthetic import SyntheticFigures

    return np.stack([e.joints for e in SyntheticFigures(8, seed=0)])


def test_scripts_end_with_the_reason_for_a_bad_checkpoint(tmp_path):
    from torchparse.cli import eval_main

    (tmp_path / "cut.pt").write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(SystemExit, match=r"error: cannot read .*cut\.pt"):
        eval_main(["--checkpoint", str(tmp_path / "cut.pt")])
    with pytest.raises(SystemExit, match="error: checkpoint not found"):
        parse_main(["x.jpg", "--out", str(tmp_path), "--checkpoint", str(tmp_path / "none.pt")])


# -- options ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "option, message",
    [
        (["--orientations", "0"], "--orientations must be >= 1, got 0"),
        (["--lr", "-0.1"], "learning rate must be positive"),
        (["--epochs", "-1"], "epochs must be a whole number >= 0"),
        (["--batch-size", "0"], "batch_size must be a whole number >= 1"),
        (["--bin-coverage", "1.5"], "--bin-coverage must be in"),
        (["--stride", "500"], "--stride 500 is larger than the smallest training image side"),
        (["--folds", "1"], "--folds must be 0 (in-sample parses) or at least 2, got 1"),
        (["--stacked-iterations", "0"], "--stacked-iterations must be >= 1, got 0"),
        (["--region-weight-decay", "-1"], "--region-weight-decay must be >= 0, got -1.0"),
        (["--validation", "-2"], "--validation must be >= 0, got -2"),
        (["--validation", "4"], "--validation 4: the training split has 4 images"),
    ],
)
def test_nonsensical_training_options_end_the_run_naming_them(option, message, tmp_path):
    from torchparse.cli import train_main

    args = ["--out", str(tmp_path), "--train-images", "4", "--test-images", "2", "--epochs", "1", *option]
    with pytest.raises(SystemExit, match=re.escape(message)):
        train_main(args)
    assert not (tmp_path / "edge.pt").exists()


def test_negative_iterations_are_refused(tmp_path):
    from torchparse.cli import eval_main

    with pytest.raises(SystemExit, match="--iterations must be >= 0"):
        eval_main(["--pretrained", "parse", "--iterations", "-1"])
    with pytest.raises(SystemExit, match="--iterations must be >= 0"):
        parse_main(["x.jpg", "--out", str(tmp_path), "--iterations", "-2"])


def test_train_config_checks_its_values():
    from torchparse.learning.learn import TrainConfig

    with pytest.raises(ValueError, match="learning rate"):
        TrainConfig(lr=float("nan"))
    with pytest.raises(ValueError, match="optimizer"):
        TrainConfig(optimizer="lbfgs")


def test_a_data_set_with_an_unreadable_image_is_evaluated_without_it(tmp_path, colour_image, caplog):
    from torchparse.cli import RunConfig, UsageError, load_split

    (tmp_path / "images").mkdir()
    _write(tmp_path / "images" / "a.png", colour_image)
    (tmp_path / "images" / "b.jpg").write_text("not a picture")
    coco = {
        "images": [
            {"id": 1, "file_name": "a.png", "width": 70, "height": 90},
            {"id": 2, "file_name": "b.jpg", "width": 70, "height": 90},
        ],
        "annotations": [
            {"id": i, "image_id": i, "category_id": 1, "num_keypoints": 2, "keypoints": [10, 10, 2, 30, 40, 2]}
            for i in (1, 2)
        ],
        "categories": [{"id": 1, "name": "thing", "keypoints": ["top", "bottom"], "skeleton": [[1, 2]]}],
    }
    (tmp_path / "test.json").write_text(json.dumps(coco))
    tree = {
        "keypoints": ["top", "bottom"],
        "keypoint_mirror": [0, 1],
        "parts": [{"name": "stick", "parent": None, "proximal": ["top"], "distal": ["bottom"]}],
    }
    (tmp_path / "tree.json").write_text(json.dumps(tree))
    config = RunConfig(dataset="coco", root=str(tmp_path), part_tree=str(tmp_path / "tree.json"))
    with caplog.at_level(logging.ERROR):
        data = load_split(config, "test")
    assert data.names == ["a.png"] and len(data.skipped) == 1 and "b.jpg" in data.skipped[0]
    assert "b.jpg" in caplog.text
    # a part tree over other keypoint names than the file's is refused, naming them
    stick = {"name": "stick", "parent": None, "proximal": ["top"], "distal": ["tail"]}
    (tmp_path / "tree.json").write_text(json.dumps({**tree, "keypoints": ["top", "tail"], "parts": [stick]}))
    with pytest.raises(UsageError, match=r"the data set has no \['tail'\]"):
        load_split(config, "test")
    (tmp_path / "tree.json").write_text(json.dumps({**tree, "keypoints": ["top", "tail"]}))
    with pytest.raises(UsageError, match=r"--part-tree .*tree\.json: part 'stick' uses keypoint 'bottom'"):
        load_split(config, "test")
    (tmp_path / "tree.json").write_text(json.dumps({**tree, "keypoints": ["bottom", "top"]}))
    with pytest.raises(UsageError, match="another order"):
        load_split(config, "test")


def test_a_joint_without_coordinates_is_unlabelled():
    from pathlib import Path

    from torchparse.data import ParseDataset

    root = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "PARSE"
    if not root.is_dir():
        pytest.skip(f"the PARSE data set is not at {root}")
    data = ParseDataset(root, "train")
    data._joints[data.indices[0], 3] = np.nan  # as a label file with a missing joint would hold
    example = data[0]
    assert not example.labelled[3] and not example.visible[3] and np.isnan(example.joints[3]).all()
    assert example.labelled.sum() == 13


def test_joints_outside_the_image_are_reported_and_joints_without_coordinates_unlabelled(caplog):
    from torchparse.data import Example
    from torchparse.learning.learn import prepare

    image = np.zeros((40, 30, 3), np.uint8)
    inside = np.array([[5.0, 5.0], [10.0, 20.0]])
    outside = np.array([[5.0, 5.0], [45.0, 20.0]])  # x beyond the 30-pixel width
    missing = np.array([[5.0, np.nan], [10.0, 20.0]])
    examples = [
        Example(image, j, np.ones(2, bool), np.ones(2, bool), name)
        for j, name in ((inside, "in.png"), (outside, "out.png"), (missing, "nan.png"))
    ]
    with caplog.at_level(logging.WARNING):
        data = prepare(examples, lambda im: torch.zeros(1, *im.shape[:2]))
    assert "1 of 3 images have labelled joints outside the image, e.g. out.png: joint 1 at (45.0, 20.0)" in caplog.text
    assert data.labelled.tolist() == [[True, True], [True, True], [False, True]]


# -- labels ----------------------------------------------------------------------------------------


def test_label_files_of_the_wrong_shape_are_named_errors(tmp_path):
    scipy_io = pytest.importorskip("scipy.io", reason="writing .mat files needs scipy (a dev dependency)")
    from torchparse.data import LSPDataset, ParseDataset

    scipy_io.savemat(tmp_path / "labels.mat", {"ptsAll": np.zeros((13, 2, 305))})
    with pytest.raises(ValueError, match=r"expected a variable 'ptsAll' of shape \(14, 2, N\), got \(13, 2, 305\)"):
        ParseDataset(tmp_path)
    scipy_io.savemat(tmp_path / "labels.mat", {"ptsAll": np.zeros((14, 2, 50))})
    with pytest.raises(ValueError, match=r"ptsAll labels 50 images, split 'train' needs 1\.\.100"):
        ParseDataset(tmp_path)
    scipy_io.savemat(tmp_path / "joints.mat", {"joints": np.zeros((2, 14, 10))})
    with pytest.raises(ValueError, match=r"expected a variable 'joints' of shape \(3, 14, N\)"):
        LSPDataset(tmp_path)


# -- a training process killed at any moment -------------------------------------------------------


def test_killing_training_at_any_moment_leaves_a_loadable_checkpoint(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from torchparse.learning.learn import load_checkpoint

    out = tmp_path / "run"
    args = ["--out", str(out), "--train-images", "24", "--test-images", "2", "--orientations", "6"]
    args += ["--epochs", "200", "--region-epochs", "0", "--batch-size", "4"]
    process = subprocess.Popen(
        [sys.executable, "-m", "torchparse", "train", *args],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        while not (out / "edge.pt").exists():  # the first epoch's checkpoint
            assert process.poll() is None and time.monotonic() < deadline, "training ended or stalled"
            time.sleep(0.05)
        for delay in (0.37, 0.11, 0.23):  # kill while it trains and writes later epochs
            time.sleep(delay)
            _, saved = load_checkpoint(out / "edge.pt")  # loadable while being rewritten
            assert saved["epoch"] >= 1
        assert process.poll() is None, "training ended before it could be killed"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    _, saved = load_checkpoint(out / "edge.pt")
    assert saved["epoch"] >= 1 and saved["epoch"] == len(saved["history"])


def test_new_training_options_are_refused_with_their_names(tmp_path):
    from torchparse.cli import eval_main, train_main

    with pytest.raises(SystemExit, match="needs --validation N"):
        eval_main(["--pretrained", "parse", "--split", "validation"])
    with pytest.raises(SystemExit, match=r"--feature-stride 8 must divide --stride 4.*--augment-scale >= 1"):
        conv = ["--features", "conv", "--stride", "4", "--feature-stride", "8"]
        train_main(["--out", str(tmp_path), *conv, "--augment-scale", "0.5"])
    with pytest.raises(SystemExit, match="--extra must be DATASET=ROOT or DATASET=ROOT@N"):
        train_main(["--out", str(tmp_path), "--extra", "lsp=somewhere@many"])
    with pytest.raises(SystemExit, match=r"--crop-margin must be >= 0.*--region-lr must be positive"):
        train_main(["--out", str(tmp_path), "--crop-margin", "-1", "--region-lr", "0"])
