"""Edge features on synthetic images with known edges, and the filter picture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import torchparse as tp
from torchparse.evaluation.viz import filter_image, save_filter_image
from torchparse.unary.features import edge_map, edge_maps, oriented_edge_map, oriented_edges

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "PARSE"


def rectangle(height: int = 60, width: int = 50, box: tuple[int, int, int, int] = (15, 10, 45, 40)) -> np.ndarray:
    """Black RGB image with a white filled rectangle over rows y0..y1-1 and columns x0..x1-1."""
    y0, x0, y1, x1 = box
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[y0:y1, x0:x1] = 255
    return image


def distance_to_border(shape: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    """Chebyshev distance (pixels) of every pixel to the rectangle's outermost ring of pixels."""
    y0, x0, y1, x1 = box
    ring = np.zeros(shape, dtype=bool)
    ring[y0:y1, x0:x1] = True
    ring[y0 + 1 : y1 - 1, x0 + 1 : x1 - 1] = False
    ry, rx = np.nonzero(ring)
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return np.maximum(np.abs(ys[..., None] - ry), np.abs(xs[..., None] - rx)).min(-1)


# -- edge maps ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("blur", [0.0, 1.0])
def test_rectangle_edges_lie_on_its_border(blur):
    box = (15, 10, 45, 40)
    image = rectangle(box=box)
    edges = edge_map(image, blur=blur)
    assert edges.shape == (1, 60, 50) and edges.dtype == torch.float32
    assert set(edges.unique().tolist()) <= {0.0, 1.0}
    on = edges[0].numpy() > 0
    dist = distance_to_border(on.shape, box)
    assert on.any()
    assert dist[on].max() <= 1.0, "an edge pixel more than 1 px from the border"
    # Every side of the rectangle is found along its whole length (away from the corners).
    y0, x0, y1, x1 = box
    for rows, cols in [
        (slice(y0 - 1, y0 + 1), slice(x0 + 2, x1 - 2)),
        (slice(y1 - 1, y1 + 1), slice(x0 + 2, x1 - 2)),
    ]:
        assert on[rows, cols].any(0).all()
    for rows, cols in [
        (slice(y0 + 2, y1 - 2), slice(x0 - 1, x0 + 1)),
        (slice(y0 + 2, y1 - 2), slice(x1 - 1, x1 + 1)),
    ]:
        assert on[rows, cols].any(1).all()
    # Nothing deep inside or far outside.
    assert not on[dist > 1].any()


def test_edge_map_matches_plain_canny_of_the_grey_image():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (40, 30, 3), dtype=np.uint8), (0, 0), 2.0)
    image = np.ascontiguousarray(np.clip(image.astype(int) * 3 - 200, 0, 255).astype(np.uint8))
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    expected = cv2.Canny(grey, 20, 40, L2gradient=True) > 0
    assert expected.any()
    np.testing.assert_array_equal(edge_map(image, low=20, high=40, blur=0)[0].numpy() > 0, expected)


def test_uniform_image_has_no_edges():
    assert edge_map(np.full((20, 30, 3), 77, np.uint8)).sum() == 0


def test_batch_forms_agree():
    a, b = rectangle(), rectangle(box=(5, 5, 30, 20))
    single = torch.stack([edge_map(a), edge_map(b)])
    from_list, sizes = edge_maps([a, b])
    from_array, _ = edge_maps(np.stack([a, b]))
    from_tensor, _ = edge_maps(torch.from_numpy(np.stack([a, b])))
    one, one_size = edge_maps(a)
    assert from_list.shape == (2, 1, 60, 50)
    torch.testing.assert_close(from_list, single)
    torch.testing.assert_close(from_array, single)
    torch.testing.assert_close(from_tensor, single)
    torch.testing.assert_close(one, single[:1])
    assert sizes.tolist() == [[60, 50], [60, 50]] and one_size.tolist() == [[60, 50]]


def test_images_of_different_sizes_are_padded_bottom_right():
    small = rectangle(30, 20, box=(5, 5, 25, 15))
    tall = rectangle(70, 25, box=(10, 5, 60, 20))
    wide = rectangle(40, 60, box=(10, 10, 30, 50))
    features, sizes = edge_maps([small, tall, wide])
    assert features.shape == (3, 1, 70, 60) and features.dtype == torch.float32
    assert sizes.dtype == torch.long and sizes.tolist() == [[30, 20], [70, 25], [40, 60]]
    for b, image in enumerate([small, tall, wide]):
        h, w = image.shape[:2]
        torch.testing.assert_close(features[b, :, :h, :w], edge_map(image))
        assert features[b, :, h:].sum() == 0 and features[b, :, :, w:].sum() == 0
    oriented, sizes2 = oriented_edges([small, tall, wide], num_bins=3)
    assert oriented.shape == (3, 3, 70, 60) and torch.equal(sizes2, sizes)
    torch.testing.assert_close(oriented.sum(1, keepdim=True), features)


@pytest.mark.parametrize(
    ("bad", "error", "match"),
    [
        (np.zeros((10, 10, 3), np.float32), TypeError, "uint8"),
        (np.zeros((10, 10), np.uint8), ValueError, r"\(H, W, 3\)"),
        (np.zeros((10, 10, 4), np.uint8), ValueError, "alpha"),
        (np.zeros((0, 10, 3), np.uint8), ValueError, "empty"),
        (np.zeros((2, 2, 10, 10, 3), np.uint8), ValueError, r"\(B, H, W, 3\)"),
        ([], ValueError, "empty list"),
        ([np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 3), np.int64)], TypeError, "image 1"),
        ("image.png", TypeError, "list"),
        ([[1, 2, 3]], TypeError, "NumPy array"),
    ],
)
def test_bad_images_are_rejected_clearly(bad, error, match):
    with pytest.raises(error, match=match):
        edge_maps(bad)


def test_bad_parameters_are_rejected():
    image = rectangle()
    with pytest.raises(ValueError, match="thresholds"):
        edge_map(image, low=100, high=50)
    with pytest.raises(ValueError, match="blur"):
        edge_map(image, blur=-1)
    with pytest.raises(ValueError, match="num_bins"):
        oriented_edges(image, num_bins=0)
    with pytest.raises(TypeError, match="uint8"):
        edge_map(np.zeros((5, 5, 3)))


# -- oriented edges -------------------------------------------------------------------------------------


def test_vertical_and_horizontal_edges_land_in_different_channels():
    vertical = np.zeros((40, 40, 3), np.uint8)
    vertical[:, 20:] = 255  # a vertical step edge
    horizontal = np.ascontiguousarray(vertical.transpose(1, 0, 2))
    for num_bins in (2, 4, 8):
        v = oriented_edge_map(vertical, num_bins=num_bins)
        h = oriented_edge_map(horizontal, num_bins=num_bins)
        assert v.shape == (num_bins, 40, 40)
        per_channel_v, per_channel_h = v.sum((1, 2)), h.sum((1, 2))
        # Channel 0: gradient along x (vertical edges); channel num_bins // 2: horizontal edges.
        assert per_channel_v[0] > 0 and per_channel_v.sum() == per_channel_v[0]
        assert per_channel_h[num_bins // 2] > 0 and per_channel_h.sum() == per_channel_h[num_bins // 2]
    # A dark-to-light and a light-to-dark step share a channel (orientation is taken mod pi).
    flipped = np.ascontiguousarray(255 - vertical)
    assert oriented_edge_map(flipped)[0].sum() == oriented_edge_map(flipped).sum() > 0


def test_oriented_channels_partition_the_edge_map():
    rng = np.random.default_rng(1)
    image = rectangle(80, 80, box=(20, 20, 60, 60))
    cv2.circle(image, (40, 40), 15, (90, 160, 30), -1)
    noisy = np.clip(image.astype(int) + rng.integers(-20, 20, image.shape), 0, 255).astype(np.uint8)
    for num_bins in (1, 4, 6):
        oriented = oriented_edge_map(noisy, num_bins=num_bins)
        assert set(oriented.unique().tolist()) <= {0.0, 1.0}
        assert oriented.sum(0).max() <= 1  # one channel per edge pixel
        torch.testing.assert_close(oriented.sum(0, keepdim=True), edge_map(noisy))
    # The circle has edges of every orientation.
    assert (oriented_edge_map(noisy, num_bins=4).sum((1, 2)) > 0).all()


def test_oriented_features_run_through_a_tree_crf():
    image = rectangle()
    features, _ = oriented_edges([image], num_bins=4)
    crf = tp.TreeCRF(tp.Skeleton(["a", "b"], [-1, 0], [(3, 3), (3, 1)]), in_channels=4, num_orientations=4)
    with torch.no_grad():
        crf.filter_bank.filters[0][0].fill_(1.0)
    out = crf(features)
    assert out.marginals.shape == (1, 2, 4, 60, 50)
    assert torch.isfinite(out.log_partition).all()


@pytest.mark.skipif(not DATA.is_dir(), reason="the PARSE images (../shared/data/PARSE) are not here")
def test_default_edge_density_on_parse_photos():
    images = [cv2.cvtColor(cv2.imread(str(DATA / f"im{i:04d}.jpg")), cv2.COLOR_BGR2RGB) for i in (1, 50, 120, 200, 300)]
    features, sizes = edge_maps(images)
    for b, (h, w) in enumerate(sizes.tolist()):
        density = float(features[b, 0, :h, :w].mean())
        assert 0.02 < density < 0.3, f"image {b}: {density:.3f} of the pixels are edges"


# -- filter picture -------------------------------------------------------------------------------------


def small_crf(channels: int = 1) -> tp.TreeCRF:
    sk = tp.Skeleton(["torso", "left_arm"], [-1, 0], [(4, 3), (3, 2)])
    crf = tp.TreeCRF(sk, in_channels=channels, num_orientations=4)
    with torch.no_grad():
        crf.filter_bank.filters[0].zero_()
        crf.filter_bank.filters[0][0, 0, 0] = 2.0  # positive: light
        crf.filter_bank.filters[0][0, 3, 2] = -1.0  # negative: dark
        crf.filter_bank.filters[1].fill_(-0.5)
    return crf


def find_tile(image: np.ndarray) -> tuple[int, int]:
    """Top-left corner of the first tile: the first grey pixel (R = G = B) in raster order (the
    background and the anchor tick are coloured; the white names lie below the tiles)."""
    grey = (image[..., 0] == image[..., 1]) & (image[..., 1] == image[..., 2])
    ys, xs = np.nonzero(grey)
    return int(ys[0]), int(xs[0])


def test_filter_image_shows_signs_as_grey_levels():
    scale = 5
    image = filter_image(small_crf(), scale=scale)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    y, x = find_tile(image)
    tile = image[y : y + 4 * scale, x : x + 3 * scale, 0]
    # Nearest-neighbour enlargement: blocks of scale x scale equal pixels.
    blocks = tile.reshape(4, scale, 3, scale)
    assert (blocks == blocks[:, :1, :, :1]).all()
    weights = blocks[:, 0, :, 0].astype(int)
    assert weights[0, 0] == 255 and weights[3, 2] < 128 and weights[1, 1] == 128
    assert weights[0, 0] > weights[1, 1] > weights[3, 2]
    # Symmetric scaling: -1 with max |w| = 2 sits halfway between mid-grey and black.
    assert abs(weights[3, 2] - (128 - 127 / 2)) <= 1


def test_filter_image_options_and_shape_grow_with_scale():
    crf = small_crf(channels=3)
    rows = filter_image(crf, scale=3)
    mean = filter_image(crf, scale=3, channels="mean")
    first = filter_image(crf, scale=3, channels="first", normalize="global")
    assert rows.shape[1] == mean.shape[1] == first.shape[1]
    assert rows.shape[0] > mean.shape[0] == first.shape[0]
    assert filter_image(crf, scale=6).shape[0] > rows.shape[0]
    with pytest.raises(ValueError, match="scale"):
        filter_image(crf, scale=0)
    with pytest.raises(ValueError, match="channels"):
        filter_image(crf, channels="some")
    with pytest.raises(ValueError, match="normalize"):
        filter_image(crf, normalize="row")


def test_save_filter_image_writes_a_png(tmp_path):
    crf = small_crf()
    path = save_filter_image(crf, tmp_path / "filters.png", scale=4)
    assert path.is_file()
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, filter_image(crf, scale=4))
    with pytest.raises(OSError, match="could not write"):
        save_filter_image(crf, tmp_path / "missing" / "folder" / "filters.png")


def test_soften_keeps_a_line_peak_and_spreads_it():
    from torchparse.unary.features import soften

    edges = torch.zeros(1, 21, 21)
    edges[0, :, 10] = 1.0
    assert soften(edges, 0.0) is edges
    soft = soften(edges, 1.0)
    assert soft.shape == edges.shape
    torch.testing.assert_close(soft[0, 10, 10], torch.tensor(1.0), atol=0.01, rtol=0)
    assert 0.5 < soft[0, 10, 9] < 0.7 and soft[0, 10, 5] < 1e-3  # exp(-1/2) one pixel off, ~0 five off
    with pytest.raises(ValueError, match="non-negative"):
        soften(edges, -1.0)
