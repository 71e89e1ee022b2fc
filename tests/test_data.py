"""Data sets, the MAT file reader and mirroring, on the real data where it is there."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from torchparse.data.base import PARSE_JOINTS, PARSE_MIRROR, Example
from torchparse.data.coco import CocoKeypoints
from torchparse.data.lsp import LSPDataset
from torchparse.data.matfile import load_mat
from torchparse.data.parse import ParseDataset
from torchparse.data.transforms import MirroredDataset, mirror_example, mirror_map_from_names

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
PARSE_DIR = DATA / "PARSE"
LSP_DIR = DATA / "lsp-train"
HORSE_DIR = DATA / "animalpose-horse"


def needs(folder: Path):
    shown = f"../shared/{folder.relative_to(DATA.parent).as_posix()}"
    return pytest.mark.skipif(not folder.is_dir(), reason=f"{shown} not found")


# ---------------------------------------------------------------- MAT files written by hand

MI_INT8, MI_UINT8, MI_UINT16, MI_INT32, MI_UINT32, MI_DOUBLE = 1, 2, 4, 5, 6, 9
MI_MATRIX, MI_COMPRESSED, MI_UTF8 = 14, 15, 16
MX_CELL, MX_CHAR, MX_DOUBLE, MX_UINT8 = 1, 4, 6, 9


def _header(e: str, text: bytes = b"MATLAB 5.0 MAT-file, written by hand for torchparse's tests") -> bytes:
    return text.ljust(116, b" ") + b"\0" * 8 + struct.pack(e + "H", 0x0100) + struct.pack(e + "H", 0x4D49)


def _el(e: str, mtype: int, payload: bytes, small: bool = False) -> bytes:
    if small:  # small data element format: size and type share the tag's first 4 bytes
        assert len(payload) <= 4
        return struct.pack(e + "I", (len(payload) << 16) | mtype) + payload.ljust(4, b"\0")
    return struct.pack(e + "II", mtype, len(payload)) + payload + b"\0" * (-len(payload) % 8)


def _matrix(e: str, name: str, mx_class: int, dims, data: list[bytes], flags: int = 0) -> bytes:
    body = _el(e, MI_UINT32, struct.pack(e + "II", mx_class | (flags << 8), 0))
    body += _el(e, MI_INT32, struct.pack(e + f"{len(dims)}i", *dims))
    body += _el(e, MI_INT8, name.encode(), small=len(name) <= 4)
    return _el(e, MI_MATRIX, body + b"".join(data))


def _double(e: str, name: str, arr: np.ndarray) -> bytes:
    payload = np.asarray(arr, dtype=np.dtype("f8").newbyteorder(e)).ravel(order="F").tobytes()
    return _matrix(e, name, MX_DOUBLE, arr.shape, [_el(e, MI_DOUBLE, payload)])


def _compressed(e: str, element: bytes) -> bytes:
    z = zlib.compress(element)
    return struct.pack(e + "II", MI_COMPRESSED, len(z)) + z  # no padding after compressed data


@pytest.mark.parametrize("e", ["<", ">"], ids=["little-endian", "big-endian"])
def test_mat_by_hand_roundtrip(tmp_path, e):
    a = np.arange(6, dtype=np.float64).reshape(2, 3) * 1.5 - 2.0
    b = np.arange(24, dtype=np.float64).reshape(2, 3, 4) ** 2
    small = np.array([[7.25]])
    u16 = np.frombuffer("hi".encode("utf-16-le" if e == "<" else "utf-16-be"), dtype=np.uint8).tobytes()
    cells = [
        _matrix(e, "", MX_CHAR, (1, 3), [_el(e, MI_UTF8, b"abc")]),
        _matrix(e, "", MX_CHAR, (1, 2), [_el(e, MI_UINT16, u16)]),
        _double(e, "", np.array([[1.0, 2.0]])),
    ]
    data = _header(e)
    data += _double(e, "a", a)
    data += _compressed(e, _double(e, "bcomp", b))  # odd-sized compressed element, then more
    data += _compressed(e, _double(e, "s", small))
    data += _matrix(e, "cellvar", MX_CELL, (1, 3), cells)
    # a double array stored as miUINT8 (as MATLAB does for small integers); logical flag on uint8 class
    data += _matrix(e, "u", MX_DOUBLE, (1, 3), [_el(e, MI_UINT8, bytes([1, 2, 250]))])
    data += _matrix(e, "mask", MX_UINT8, (2, 1), [_el(e, MI_UINT8, bytes([1, 0]))], flags=0x02)
    path = tmp_path / "hand.mat"
    path.write_bytes(data)

    out = load_mat(path)
    assert list(out) == ["a", "bcomp", "s", "cellvar", "u", "mask"]
    np.testing.assert_array_equal(out["a"], a)
    assert out["a"].dtype == np.float64 and out["a"].shape == (2, 3)
    np.testing.assert_array_equal(out["bcomp"], b)  # column-major order, 3-D
    assert out["s"].shape == (1, 1) and out["s"][0, 0] == 7.25
    assert out["cellvar"][:2] == ["abc", "hi"]
    np.testing.assert_array_equal(out["cellvar"][2], [[1.0, 2.0]])
    assert out["u"].dtype == np.float64 and out["u"].tolist() == [[1.0, 2.0, 250.0]]
    assert out["mask"].dtype == bool and out["mask"].tolist() == [[True], [False]]


def test_mat_refuses_unsupported(tmp_path):
    v73 = tmp_path / "v73.mat"
    v73.write_bytes(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    with pytest.raises(ValueError, match=r"v7\.3.*HDF5"):
        load_mat(v73)
    v4 = tmp_path / "v4.mat"
    v4.write_bytes(b"\0" * 200)
    with pytest.raises(ValueError, match="level-5"):
        load_mat(v4)
    cut = tmp_path / "cut.mat"
    cut.write_bytes((_header("<") + _double("<", "a", np.ones((3, 3))))[:-20])
    with pytest.raises(ValueError, match="truncated"):
        load_mat(cut)
    obj = tmp_path / "obj.mat"
    obj.write_bytes(_header("<") + _matrix("<", "f", 16, (1, 1), []))
    with pytest.raises(ValueError, match="unsupported MATLAB function handle"):
        load_mat(obj)
    with pytest.raises(FileNotFoundError, match=r"nope\.mat"):
        load_mat(tmp_path / "nope.mat")


# ---------------------------------------------------------------- MAT reader on the real files


@needs(PARSE_DIR)
def test_mat_parse_labels():
    d = load_mat(PARSE_DIR / "labels.mat")
    pts = d["ptsAll"]
    assert pts.shape == (14, 2, 305) and pts.dtype == np.float64
    np.testing.assert_allclose(pts[0, :, 0], [79.97791684, 194.41749564], atol=1e-6)  # image 1, joint 1
    np.testing.assert_allclose(pts[13, :, 0], [78.74242513, 55.50402242], atol=1e-6)  # its head top
    # PARSE names the sides by the image: its "lank" is our (the person's) right ankle
    sides = "lank lkne lhip rhip rkne rank lwr lelb lsho rsho relb rwr hbot htop"
    assert d["segmentTypes"] == sides.split(" ")


@needs(LSP_DIR)
def test_mat_lsp_joints():
    j = load_mat(LSP_DIR / "joints.mat")["joints"]
    assert j.shape == (3, 14, 1000) and j.dtype == np.float64
    np.testing.assert_allclose(j[:, 0, 0], [29.74645941, 143.34544031, 0.0], atol=1e-6)
    assert set(np.unique(j[2]).tolist()) == {0.0, 1.0}


@needs(DATA)
def test_mat_matches_scipy():
    sio = pytest.importorskip("scipy.io", reason="scipy not installed: no cross-check of the MAT reader")
    for path, name in [(PARSE_DIR / "labels.mat", "ptsAll"), (LSP_DIR / "joints.mat", "joints")]:
        if path.is_file():
            np.testing.assert_array_equal(load_mat(path)[name], sio.loadmat(path)[name])


@pytest.mark.parametrize("compress", [False, True], ids=["plain", "compressed"])
def test_mat_reads_scipy_files(tmp_path, compress):
    sio = pytest.importorskip("scipy.io", reason="scipy not installed: no cross-check of the MAT reader")
    src = {
        "x": np.arange(24.0).reshape(2, 3, 4),
        "i": np.arange(5, dtype=np.int16).reshape(1, 5),
        "c": np.array([[1 + 2j, 3 - 1j]]),
        "f": np.float32([[1.5, 2.5]]),
        "empty": np.zeros((0, 3)),
        "s": "hello",
        "cell": np.array([["a", np.eye(2)]], dtype=object),
        "st": {"f1": np.array([[1.0]]), "f2": "txt"},
    }
    path = tmp_path / "scipy.mat"
    sio.savemat(path, src, do_compression=compress)
    out = load_mat(path)
    for k in ("x", "i", "c", "f", "empty"):
        assert out[k].dtype == src[k].dtype
        np.testing.assert_array_equal(out[k], src[k])
    assert out["s"] == "hello"
    assert out["cell"][0] == "a"
    np.testing.assert_array_equal(out["cell"][1], np.eye(2))
    assert out["st"]["f2"] == "txt" and out["st"]["f1"].tolist() == [[1.0]]


# ---------------------------------------------------------------- PARSE


@needs(PARSE_DIR)
def test_parse_splits():
    sizes = {split: len(ParseDataset(PARSE_DIR, split)) for split in ("train", "test", "all")}
    assert sizes == {"train": 100, "test": 205, "all": 305}
    test = ParseDataset(PARSE_DIR, "test")
    assert test.indices[0] == 100 and test.names[0] == "im0101.jpg" and test.names[-1] == "im0305.jpg"
    with pytest.raises(ValueError, match="split"):
        ParseDataset(PARSE_DIR, "val")


@needs(PARSE_DIR)
def test_parse_examples():
    ds = ParseDataset(PARSE_DIR, "all")
    assert ds.joint_names == PARSE_JOINTS and tuple(ds.mirror_map) == PARSE_MIRROR
    ex = ds[0]
    assert isinstance(ex, Example) and ex.name == "im0001.jpg"
    np.testing.assert_allclose(ex.joints[0], [78.97791684, 193.41749564], atol=1e-6)  # 0-based
    # RGB, not BGR
    bgr = cv2.imread(str(PARSE_DIR / "im0001.jpg"))
    np.testing.assert_array_equal(ex.image, bgr[:, :, ::-1])
    # the person's right ankle is on the image's left for this frontal person
    assert ex.joints[PARSE_JOINTS.index("right_ankle"), 0] < ex.joints[PARSE_JOINTS.index("left_ankle"), 0]
    for ex in ds:
        H, W = ex.image.shape[:2]
        assert ex.image.dtype == np.uint8 and ex.image.ndim == 3 and ex.image.shape[2] == 3
        assert ex.joints.shape == (14, 2) and ex.joints.dtype == np.float64
        assert ex.visible.all() and ex.labelled.all()
        assert (ex.joints >= -1).all() and (ex.joints[:, 0] <= W).all() and (ex.joints[:, 1] <= H).all()
    with pytest.raises(IndexError):
        ds[305]
    assert ds[-1].name == "im0305.jpg"


# ---------------------------------------------------------------- LSP


@needs(LSP_DIR)
def test_lsp():
    ds = LSPDataset(LSP_DIR)
    assert len(ds) == 1000 and len(LSPDataset(LSP_DIR, "all")) == 1000
    assert ds.joint_names == PARSE_JOINTS and tuple(ds.mirror_map) == PARSE_MIRROR
    ex = ds[0]
    assert ex.name == "im0001.jpg" and ex.image.dtype == np.uint8 and ex.image.shape[2] == 3
    np.testing.assert_allclose(ex.joints[0], [28.74645941, 142.34544031], atol=1e-6)
    occluded, total = 0, 0
    for ex in ds:
        H, W = ex.image.shape[:2]
        assert ex.labelled.all()
        assert (ex.joints >= -1).all() and (ex.joints[:, 0] <= W).all() and (ex.joints[:, 1] <= H).all()
        occluded += int((~ex.visible).sum())
        total += ex.visible.size
    assert 0.06 < occluded / total < 0.08  # about 7%
    with pytest.raises(ValueError, match=r"split 'test'.*no images"):
        LSPDataset(LSP_DIR, "test")


# ---------------------------------------------------------------- COCO (horses)


def _horse(split: str) -> CocoKeypoints:
    return CocoKeypoints(HORSE_DIR / "images", HORSE_DIR / f"{split}.json")


@needs(HORSE_DIR)
def test_coco_horses():
    train, test = _horse("train"), _horse("test")
    assert (len(train), len(test)) == (100, 100)
    assert len(train.joint_names) == 20 and train.joint_names[0] == "left_eye"
    missing, total = 0, 0
    for ds in (train, test):
        for ex in ds:
            assert ex.joints.shape == (20, 2) and ex.image.dtype == np.uint8 and ex.image.shape[2] == 3
            assert np.isnan(ex.joints[~ex.labelled]).all() and np.isfinite(ex.joints[ex.labelled]).all()
            np.testing.assert_array_equal(ex.visible, ex.labelled)  # only v in {0, 2} in this set
            assert set(ex.meta) >= {"annotation_id", "image_id", "bbox"}
            missing += int((~ex.labelled).sum())
            total += ex.labelled.size
    assert 0.15 < missing / total < 0.19  # about 17%
    assert train[0].name == "ho1.jpeg" and test[0].name == "ho101.jpeg"


def test_coco_by_hand(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 6, 3), np.uint8))
    kp_names = ["nose", "left_eye", "right_eye"]
    data = {
        "images": [{"id": 7, "file_name": "a.png", "height": 4, "width": 6}],
        "categories": [
            {"id": 1, "name": "cat", "keypoints": kp_names},
            {"id": 2, "name": "dog", "keypoints": kp_names},
        ],
        "annotations": [
            {"id": 10, "image_id": 7, "category_id": 1, "iscrowd": 0, "bbox": [0, 0, 5, 3],
             "keypoints": [1, 2, 2, 3, 1, 1, 0, 0, 0]},
            {"id": 11, "image_id": 7, "category_id": 1, "iscrowd": 1, "keypoints": [1, 2, 2] * 3},
            {"id": 12, "image_id": 7, "category_id": 1, "iscrowd": 0, "keypoints": [0, 0, 0] * 3},
            {"id": 13, "image_id": 7, "category_id": 2, "iscrowd": 0, "keypoints": [1, 1, 2] * 3},
        ],
    }  # fmt: skip
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"2 categories.*'cat'.*'dog'"):
        CocoKeypoints(tmp_path, ann)
    with pytest.raises(ValueError, match="no category with name 'cow'"):
        CocoKeypoints(tmp_path, ann, category="cow")
    assert len(CocoKeypoints(tmp_path, ann, category=2)) == 1
    ds = CocoKeypoints(tmp_path, ann, category="cat")
    assert len(ds) == 1 and ds.mirror_map == (0, 2, 1)  # crowd and unlabelled annotations skipped
    ex = ds[0]
    assert ex.image.shape == (4, 6, 3) and ex.name == "a.png"
    assert ex.meta == {"annotation_id": 10, "image_id": 7, "bbox": [0, 0, 5, 3]}
    assert ex.labelled.tolist() == [True, True, False] and ex.visible.tolist() == [True, False, False]
    np.testing.assert_array_equal(ex.joints[:2], [[1, 2], [3, 1]])
    assert np.isnan(ex.joints[2]).all()
    m = mirror_example(ex, ds.mirror_map)
    np.testing.assert_array_equal(m.joints[[0, 2]], [[4, 2], [2, 1]])  # x -> 5 - x, eyes swapped
    assert m.labelled.tolist() == [True, False, True] and np.isnan(m.joints[1]).all()


# ---------------------------------------------------------------- mirroring


def test_mirror_map_from_names():
    assert mirror_map_from_names(PARSE_JOINTS) == PARSE_MIRROR
    names = ["l_eye", "r_eye", "Left Hand", "Right Hand", "LEFT_FOOT", "RIGHT_FOOT", "neck", "leftover"]
    assert mirror_map_from_names(names) == (1, 0, 3, 2, 5, 4, 6, 7)
    with pytest.raises(ValueError, match="partner 'right_ear'"):
        mirror_map_from_names(["left_ear", "nose"])


@needs(HORSE_DIR)
def test_mirror_map_horse():
    names = _horse("train").joint_names
    perm = mirror_map_from_names(names)
    assert sorted(perm) == list(range(20))
    assert all(perm[perm[j]] == j for j in range(20))  # an involution
    for j, name in enumerate(names):
        if name.startswith("left_"):
            assert names[perm[j]] == "right_" + name[5:]
        elif name.startswith("right_"):
            assert names[perm[j]] == "left_" + name[6:]
        else:
            assert perm[j] == j


def _assert_same(a: Example, b: Example) -> None:
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-9)  # (W-1) - ((W-1) - x) may round
    np.testing.assert_array_equal(a.visible, b.visible)
    np.testing.assert_array_equal(a.labelled, b.labelled)
    assert a.name == b.name and a.meta == b.meta


def test_mirror_synthetic():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    joints = rng.uniform(0, 6, (3, 2))
    joints[1] = np.nan
    ex = Example(image, joints, np.array([True, False, False]), np.array([True, False, True]), "x.png", {"k": 1})
    m = mirror_example(ex, (2, 1, 0))
    assert m.name == "x.png#mirror" and m.meta == {"k": 1, "mirrored": True}
    np.testing.assert_array_equal(m.image, image[:, ::-1])
    np.testing.assert_allclose(m.joints[0], [6 - joints[2, 0], joints[2, 1]])
    assert m.visible.tolist() == [False, False, True] and m.labelled.tolist() == [True, False, True]
    _assert_same(mirror_example(m, (2, 1, 0)), ex)
    with pytest.raises(ValueError, match="permutation"):
        mirror_example(ex, (0, 0, 1))


@needs(PARSE_DIR)
def test_mirror_parse():
    ds = ParseDataset(PARSE_DIR, "train")
    ex = ds[0]
    W = ex.image.shape[1]
    m = mirror_example(ex, ds.mirror_map)
    assert m.name == "im0001.jpg#mirror" and m.meta["mirrored"] is True
    lw, rw = PARSE_JOINTS.index("left_wrist"), PARSE_JOINTS.index("right_wrist")
    np.testing.assert_allclose(m.joints[lw], [W - 1 - ex.joints[rw, 0], ex.joints[rw, 1]])
    np.testing.assert_array_equal(m.image[:, 0], ex.image[:, W - 1])
    # after the flip the (new) right ankle is again on the image's left
    assert m.joints[PARSE_JOINTS.index("right_ankle"), 0] < m.joints[PARSE_JOINTS.index("left_ankle"), 0]
    _assert_same(mirror_example(m, ds.mirror_map), ex)

    both = MirroredDataset(ds)
    assert len(both) == 200 and both.joint_names == PARSE_JOINTS and both.mirror_map == PARSE_MIRROR
    assert both[0].name == "im0001.jpg" and both[100].name == "im0001.jpg#mirror"
    _assert_same(both[100], m)
    assert both[-1].name == "im0100.jpg#mirror"
    with pytest.raises(IndexError):
        both[200]


# ---------------------------------------------------------------- errors for a wrong root


def test_wrong_roots(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"PARSE folder not found: .*nowhere"):
        ParseDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"labels\.mat"):
        ParseDataset(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"LSP folder not found: .*nowhere"):
        LSPDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"joints\.mat"):
        LSPDataset(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"annotation file not found: .*none\.json"):
        CocoKeypoints(tmp_path, tmp_path / "none.json")
    (tmp_path / "a.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=r"image folder not found: .*noimg"):
        CocoKeypoints(tmp_path / "noimg", tmp_path / "a.json")


@needs(PARSE_DIR)
def test_parse_missing_image(tmp_path):
    (tmp_path / "labels.mat").write_bytes((PARSE_DIR / "labels.mat").read_bytes())
    with pytest.raises(FileNotFoundError, match=r"none of the 100 PARSE image\(s\).*im0001\.jpg"):
        ParseDataset(tmp_path)


@needs(PARSE_DIR)
def test_parse_with_fewer_images_than_labels_and_the_reverse(tmp_path, caplog):
    import logging

    (tmp_path / "labels.mat").write_bytes((PARSE_DIR / "labels.mat").read_bytes())
    for name in ("im0001.jpg", "im0002.jpg", "im0306.jpg"):
        (tmp_path / name).symlink_to(PARSE_DIR / ("im0001.jpg" if name == "im0306.jpg" else name))
    with caplog.at_level(logging.WARNING):
        data = ParseDataset(tmp_path)
    assert "98 PARSE image(s) of split 'train' not found, first: " in caplog.text and "im0003.jpg" in caplog.text
    assert "1 PARSE image(s) in" in caplog.text and "have no labels and are not used, first: im0306.jpg" in caplog.text
    assert len(data) == 100 and data[1].image.shape[2] == 3
    with pytest.raises(FileNotFoundError, match=r"im0003\.jpg"):  # batch runs skip it with this reason
        data[2]


def test_resized_and_first_images_scale_joints_with_the_image():
    from torchparse.data import FirstImages, Resized, SyntheticFigures

    data = SyntheticFigures(3, seed=0, image_size=(60, 40))
    small = Resized(data, 30)
    example, original = small[1], data[1]
    assert example.image.shape == (30, 20, 3)
    np.testing.assert_allclose(example.joints, (original.joints + 0.5) * 0.5 - 0.5)
    assert len(FirstImages(data, 2)) == 2 and len(FirstImages(data, 10)) == 3
    with pytest.raises(IndexError):
        FirstImages(data, 2)[2]
    with pytest.raises(ValueError, match="longest_side"):
        Resized(data, 2)


# ---------------------------------------------------------------- LSP-extended

LSPET_DIR = DATA / "lspet"


@needs(LSPET_DIR)
def test_lsp_extended_reads_its_own_layout_and_flags():
    from torchparse.data import LSPExtendedDataset

    ds = LSPExtendedDataset(LSPET_DIR)
    assert len(ds) == 10000 and (ds.names[0], ds.names[-1]) == ("im00001.jpg", "im10000.jpg")
    assert ds.joint_names == PARSE_JOINTS
    labelled = np.isfinite(ds._joints).all(-1)
    assert 0.86 < labelled.mean() < 0.90  # the README: 88% annotated (flag 1)
    ex = ds[0]
    width = ex.image.shape[1]
    assert not ex.labelled[0] and np.isnan(ex.joints[0]).all()  # flag 0: junk coordinates, unlabelled
    assert (ex.joints[ex.labelled] > -2).all() and (ex.joints[ex.labelled, 0] < width + 2).all()
    assert len(LSPExtendedDataset(LSPET_DIR, limit=7)) == 7
    with pytest.raises(ValueError, match=r"LSP-extended's layout.*LSPExtendedDataset"):
        LSPDataset(LSPET_DIR)


@needs(LSP_DIR)
def test_lsp_extended_refuses_lsp_labels():
    from torchparse.data import LSPExtendedDataset

    with pytest.raises(ValueError, match="LSP's layout: read it with LSPDataset"):
        LSPExtendedDataset(LSP_DIR)
