"""Checks of torchparse's documented conventions against hand-computed values and against a
separate reference implementation written from the docstrings (not from the library's helpers).

Conventions under test (see torchparse/rotation.py and torchparse/part.py):

* orientation ``t`` has angle ``theta_t = 2 pi t / T``; ``theta = 0`` points the part down the image
  (+y); positive angles turn counter-clockwise as displayed with y down, so at 90 degrees a part
  that pointed down points right (+x). A vector ``(dy, dx)`` becomes
  ``(dy cos - dx sin, dy sin + dx cos)``;
* a filter's anchor is the centre of pixel ``(0, w // 2)``;
* ``mu`` is rotated by the parent's angle, divided by the stride, rounded half away from zero;
* spatial bin ``k`` in ``-(n//2) .. n//2`` holds deviations ``k*b - b//2 .. k*b - b//2 + b - 1``
  (``alpha[k + n//2]``), ``-inf`` outside; angular bin of ``d = (t - t') mod T`` is
  ``((d + b_theta//2) mod T) // b_theta``;
* ``phi(t, y, x)`` correlates the rotated filter with the features for the patch anchored at
  pixel ``(stride*y, stride*x)``, zero outside the image.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from torchparse import BinnedPairwise, FilterRotator, Part, Skeleton, TreeCRF, oriented_filter_responses

F64 = torch.float64


# ------------------------------------------------------------------------------------------------
# Reference implementation, written from the docstrings with plain Python arithmetic
# ------------------------------------------------------------------------------------------------


def ref_rotate(dy: float, dx: float, theta: float) -> tuple[float, float]:
    """Rotate the image vector ``(dy, dx)`` by ``theta``, counter-clockwise as displayed (y down)."""
    c, s = math.cos(theta), math.sin(theta)
    return dy * c - dx * s, dy * s + dx * c


def ref_round(v: float) -> int:
    """Nearest integer, halves away from zero (``v`` first cleaned of 1e-9 trigonometric noise)."""
    v = round(v, 9)
    return int(math.copysign(math.floor(abs(v) + 0.5), v))


def ref_offsets(mu: tuple[float, float], num_orientations: int, stride: int) -> list[tuple[int, int]]:
    out = []
    for t in range(num_orientations):
        dy, dx = ref_rotate(mu[0], mu[1], 2 * math.pi * t / num_orientations)
        out.append((ref_round(dy / stride), ref_round(dx / stride)))
    return out


def ref_spatial_bin(dev: int, n: int, b: int) -> int | None:
    """Index into ``alpha`` (``k + n//2``) of the bin holding deviation ``dev``, or None."""
    for k in range(-(n // 2), n // 2 + 1):
        lo = k * b - b // 2
        if lo <= dev <= lo + b - 1:
            return k + n // 2
    return None


def ref_angle_bin(d: int, num_orientations: int, b_theta: int) -> int:
    return ((d + b_theta // 2) % num_orientations) // b_theta


class RefPair:
    """Reference pairwise potential of one part relative to its parent."""

    def __init__(self, part: Part, mu, num_orientations: int, stride: int, num_bins, bin_size, angle_bin_size):
        self.t = num_orientations
        self.ny, self.nx = num_bins
        self.by, self.bx = bin_size
        self.bt = angle_bin_size
        self.ay = part.alpha_y.detach().tolist()
        self.ax = part.alpha_x.detach().tolist()
        self.at = part.alpha_theta.detach().tolist()
        self.off = ref_offsets(mu, num_orientations, stride)

    def psi(self, child: tuple[int, int, int], parent: tuple[int, int, int]) -> float:
        t, y, x = child
        tp, yp, xp = parent
        oy, ox = self.off[tp]
        iy = ref_spatial_bin(y - yp - oy, self.ny, self.by)
        ix = ref_spatial_bin(x - xp - ox, self.nx, self.bx)
        if iy is None or ix is None:
            return -math.inf
        d = (t - tp) % self.t
        return self.at[ref_angle_bin(d, self.t, self.bt)] + self.ay[iy] + self.ax[ix]


def ref_cells(v: float) -> list[tuple[int, float]]:
    """Bilinear splat of a coordinate: integer cells and weights."""
    n = round(v)
    if abs(v - n) < 1e-9:
        return [(n, 1.0)]
    f = math.floor(v)
    return [(f, 1.0 - (v - f)), (f + 1, v - f)]


def ref_rotated_points(h: int, w: int, num_orientations: int):
    """For each orientation, the list of (r, c, dy, dx): where filter pixel (r, c) lands from the anchor."""
    out = []
    for t in range(num_orientations):
        theta = 2 * math.pi * t / num_orientations
        pts = []
        for r in range(h):
            for c in range(w):
                dy, dx = ref_rotate(r, c - w // 2, theta)
                pts.append((r, c, dy, dx))
        out.append(pts)
    return out


def ref_canvas(h: int, w: int, num_orientations: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """Smallest rectangle holding every splat cell of every rotation: ``(Hc, Wc), anchor``."""
    ys, xs = [], []
    for pts in ref_rotated_points(h, w, num_orientations):
        for _, _, dy, dx in pts:
            ys.extend(y for y, _ in ref_cells(dy))
            xs.extend(x for x, _ in ref_cells(dx))
    return (max(ys) - min(ys) + 1, max(xs) - min(xs) + 1), (-min(ys), -min(xs))


def ref_bank(filt: torch.Tensor, num_orientations: int) -> torch.Tensor:
    """Exact bilinear splat of every rotation onto the reference canvas, ``(T, C, Hc, Wc)``."""
    _, h, w = filt.shape
    (hc, wc), (ay, ax) = ref_canvas(h, w, num_orientations)
    bank = torch.zeros(num_orientations, filt.shape[0], hc, wc, dtype=F64)
    for t, pts in enumerate(ref_rotated_points(h, w, num_orientations)):
        for r, c, dy, dx in pts:
            for y, wy in ref_cells(dy):
                for x, wx in ref_cells(dx):
                    bank[t, :, ay + y, ax + x] += wy * wx * filt[:, r, c]
    return bank


def ref_correlate(bank: torch.Tensor, anchor: tuple[int, int], feats: torch.Tensor, stride: int) -> torch.Tensor:
    """``phi[b, t, y, x] = sum_{c,i,j} bank[t,c,i,j] * feats[b, c, s*y + i - ay, s*x + j - ax]``, zero outside."""
    num_t, _, hc, wc = bank.shape
    batch, _, height, width = feats.shape
    gh, gw = -(-height // stride), -(-width // stride)
    ay, ax = anchor
    out = torch.zeros(batch, num_t, gh, gw, dtype=F64)
    for y in range(gh):
        for x in range(gw):
            for i in range(hc):
                for j in range(wc):
                    py, px = stride * y + i - ay, stride * x + j - ax
                    if 0 <= py < height and 0 <= px < width:
                        # (1, T, C) * (B, 1, C) summed over C
                        out[:, :, y, x] += (bank[None, :, :, i, j] * feats[:, None, :, py, px]).sum(-1)
    return out


def states_of(num_t: int, gh: int, gw: int) -> list[tuple[int, int, int]]:
    """All states (t, y, x) in the row-major order of a (T, H', W') map."""
    return list(itertools.product(range(num_t), range(gh), range(gw)))


# ------------------------------------------------------------------------------------------------
# Helpers building models with random parameters
# ------------------------------------------------------------------------------------------------


def randomize(crf: TreeCRF, mus, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for i, part in enumerate(crf.parts):
            filt = crf.filter_bank.filters[i]
            filt.copy_(torch.randn(filt.shape, generator=g, dtype=F64))
            if part.has_parent:
                for alpha in (part.alpha_y, part.alpha_x, part.alpha_theta):
                    alpha.copy_(torch.randn(alpha.shape, generator=g, dtype=F64))
                part.set_mean_offset(mus[i])


def make_part(num_t, stride, num_bins, bin_size, angle_bin_size, mu, seed=0) -> Part:
    part = Part(num_t, stride, num_bins, bin_size, angle_bin_size).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for alpha in (part.alpha_y, part.alpha_x, part.alpha_theta):
            alpha.copy_(torch.randn(alpha.shape, generator=g, dtype=F64))
    part.set_mean_offset(mu)
    return part


def psi(part: Part, child: torch.Tensor, parent: torch.Tensor) -> torch.Tensor:
    """The part's pairwise term of child and parent states ``(N, 3)``, through BinnedPairwise."""
    alpha_y, alpha_x, alpha_theta, offsets, bins = part.term()
    pw = BinnedPairwise(
        [-1, 0],
        [None, alpha_y],
        [None, alpha_x],
        [None, alpha_theta],
        [None, offsets],
        [None, bins],
        part.angle_bin_size,
    )
    return pw.score(1, child, parent)


def _pairs(v):
    return (v, v) if isinstance(v, int) else tuple(v)


# ------------------------------------------------------------------------------------------------
# 1. FilterRotator
# ------------------------------------------------------------------------------------------------

# Filter (h, w) = (3, 2); anchor = pixel (0, 1) holding 2. Rows run along the part.
HAND_FILTER = [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]
# T = 4, canvas 5 x 5 with the anchor at (2, 2), worked out by hand from (dy, dx) = (r cos - u sin, r sin + u cos).
HAND_BANK_T4 = [
    # t = 0: pointing down (+y), as stored
    [[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 1, 2, 0, 0], [0, 3, 4, 0, 0], [0, 5, 6, 0, 0]],
    # t = 1 (90 deg): pointing right (+x); the left column (u = -1) swings below (+y)
    [[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, 2, 4, 6], [0, 0, 1, 3, 5], [0, 0, 0, 0, 0]],
    # t = 2 (180 deg): pointing up (-y), mirrored both ways
    [[0, 0, 6, 5, 0], [0, 0, 4, 3, 0], [0, 0, 2, 1, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]],
    # t = 3 (270 deg): pointing left (-x)
    [[0, 0, 0, 0, 0], [5, 3, 1, 0, 0], [6, 4, 2, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]],
]


def test_rotator_t4_hand_computed():
    rot = FilterRotator((3, 2), 4)
    assert rot.canvas_size == (5, 5)
    assert rot.anchor == (2, 2)
    filt = torch.tensor(HAND_FILTER, dtype=F64)[None]
    bank = rot(filt)
    assert bank.shape == (4, 1, 5, 5)
    expected = torch.tensor(HAND_BANK_T4, dtype=F64)
    for t in range(4):
        torch.testing.assert_close(bank[t, 0], expected[t], rtol=0, atol=1e-12, msg=f"orientation t={t}")


def test_rotator_t4_part_points_right_at_90_degrees():
    # A 4-long, 1-wide line: at t=1 it must run from the anchor towards +x, at t=3 towards -x.
    rot = FilterRotator((4, 1), 4)
    filt = torch.tensor([1.0, 10.0, 100.0, 1000.0], dtype=F64).view(1, 4, 1)
    bank = rot(filt)[:, 0]
    ay, ax = rot.anchor
    assert bank[0, ay : ay + 4, ax].tolist() == [1.0, 10.0, 100.0, 1000.0]  # down
    assert bank[1, ay, ax : ax + 4].tolist() == [1.0, 10.0, 100.0, 1000.0]  # right
    assert bank[2, ay - 3 : ay + 1, ax].tolist() == [1000.0, 100.0, 10.0, 1.0]  # up
    assert bank[3, ay, ax - 3 : ax + 1].tolist() == [1000.0, 100.0, 10.0, 1.0]  # left


@pytest.mark.parametrize(
    ("size", "num_t", "canvas", "anchor"),
    [
        ((3, 2), 1, (3, 2), (0, 1)),
        ((3, 2), 2, (5, 3), (2, 1)),
        ((3, 2), 4, (5, 5), (2, 2)),
        ((1, 1), 4, (1, 1), (0, 0)),
        ((4, 1), 4, (7, 7), (3, 3)),
        ((1, 4), 2, (1, 5), (0, 2)),
        ((2, 4), 4, (5, 5), (2, 2)),
    ],
)
def test_rotator_canvas_hand_computed(size, num_t, canvas, anchor):
    rot = FilterRotator(size, num_t)
    assert rot.canvas_size == canvas
    assert rot.anchor == anchor


@pytest.mark.parametrize("size", [(1, 1), (1, 2), (3, 1), (1, 4), (2, 2), (3, 4), (5, 3), (4, 6)])
def test_rotator_t1_is_identity(size):
    rot = FilterRotator(size, 1)
    assert rot.canvas_size == size
    assert rot.anchor == (0, size[1] // 2)
    filt = torch.randn(2, *size, dtype=F64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(rot(filt)[0], filt, rtol=0, atol=0)


SIZES = [(1, 1), (1, 2), (4, 1), (2, 2), (3, 4), (5, 3), (2, 6), (7, 2), (5, 6)]  # the last two drop slivers


@pytest.mark.parametrize("size", SIZES)
def test_rotator_canvas_is_smallest_rectangle(size):
    for num_t in range(1, 49):
        rot = FilterRotator(size, num_t)
        assert (rot.canvas_size, rot.anchor) == ref_canvas(*size, num_t), f"T={num_t}"


@pytest.mark.parametrize("size", SIZES)
def test_rotator_preserves_mass(size):
    g = torch.Generator().manual_seed(2)
    filt = torch.randn(3, *size, dtype=F64, generator=g) + 0.5
    for num_t in range(1, 49):
        bank = FilterRotator(size, num_t)(filt)
        torch.testing.assert_close(
            bank.sum((2, 3)), filt.sum((1, 2)).expand(num_t, -1), rtol=1e-12, atol=1e-12, msg=f"T={num_t}"
        )


@pytest.mark.parametrize("size", [(1, 1), (3, 1), (1, 4), (4, 2), (3, 3)])
def test_rotator_first_moment_follows_rotation(size):
    # Bilinear splatting keeps each pixel's centre of mass, so the centroid of rotation t relative
    # to the anchor is the filter's centroid rotated by theta_t (CCW as displayed). This checks the
    # direction and size of the angle for every T, not only multiples of 90 degrees.
    g = torch.Generator().manual_seed(3)
    filt = torch.rand(1, *size, dtype=F64, generator=g) + 0.1
    h, w = size
    rr, cc = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64) - w // 2, indexing="ij")
    m = float(filt.sum())
    cy, cx = float((filt[0] * rr).sum()) / m, float((filt[0] * cc).sum()) / m
    for num_t in (1, 2, 3, 5, 6, 7, 8, 12, 24, 48):
        rot = FilterRotator(size, num_t)
        bank = rot(filt)[:, 0]
        hc, wc = rot.canvas_size
        ay, ax = rot.anchor
        yy, xx = torch.meshgrid(torch.arange(hc, dtype=F64) - ay, torch.arange(wc, dtype=F64) - ax, indexing="ij")
        for t in range(num_t):
            ey, ex = ref_rotate(cy, cx, 2 * math.pi * t / num_t)
            got_y = float((bank[t] * yy).sum()) / m
            got_x = float((bank[t] * xx).sum()) / m
            assert abs(got_y - ey) < 1e-5 and abs(got_x - ex) < 1e-5, (num_t, t, (got_y, got_x), (ey, ex))


@pytest.mark.parametrize("num_t", [1, 2, 3, 5, 7, 8, 12, 16, 24])
@pytest.mark.parametrize("size", [(3, 2), (2, 3), (4, 1), (3, 4)])
def test_rotator_matches_reference_bilinear_splat(size, num_t):
    # The library drops splat weights <= 1e-6 and renormalises (see report), hence 1e-5.
    filt = torch.randn(2, *size, dtype=F64, generator=torch.Generator().manual_seed(4))
    bank = FilterRotator(size, num_t)(filt)
    torch.testing.assert_close(bank, ref_bank(filt, num_t), rtol=0, atol=1e-5)


@pytest.mark.parametrize(("size", "num_t"), [((3, 2), 5), ((2, 2), 8), ((1, 3), 7)])
def test_rotator_linear_and_gradcheck(size, num_t):
    rot = FilterRotator(size, num_t)
    g = torch.Generator().manual_seed(5)
    f1 = torch.randn(2, *size, dtype=F64, generator=g)
    f2 = torch.randn(2, *size, dtype=F64, generator=g)
    torch.testing.assert_close(rot(2.5 * f1 - 0.75 * f2), 2.5 * rot(f1) - 0.75 * rot(f2), rtol=1e-12, atol=1e-12)
    assert rot(torch.zeros(2, *size, dtype=F64)).abs().max() == 0
    f1.requires_grad_(True)
    assert torch.autograd.gradcheck(rot, (f1,), eps=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------------------------
# 2. Part.offsets
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mu", "num_t", "stride", "expected"),
    [
        ((4, 0), 4, 1, [(4, 0), (0, 4), (-4, 0), (0, -4)]),  # down -> right -> up -> left
        ((0, 3), 4, 2, [(0, 2), (-2, 0), (0, -2), (2, 0)]),  # right -> up; 1.5 -> 2 (away from 0)
        ((3, 1), 4, 2, [(2, 1), (-1, 2), (-2, -1), (1, -2)]),  # halves away from zero on both signs
        ((1, 0), 6, 1, [(1, 0), (1, 1), (-1, 1), (-1, 0), (-1, -1), (1, -1)]),  # cos 60 = 0.5 exactly
        ((2, 0), 8, 1, [(2, 0), (1, 1), (0, 2), (-1, 1), (-2, 0), (-1, -1), (0, -2), (1, -1)]),
        ((2.5, -0.5), 2, 1, [(3, -1), (-3, 1)]),
        (
            (3, 0),
            12,
            1,
            [(3, 0), (3, 2), (2, 3), (0, 3), (-2, 3), (-3, 2), (-3, 0), (-3, -2), (-2, -3), (0, -3), (2, -3), (3, -2)],
        ),
    ],
)
def test_offsets_hand_computed(mu, num_t, stride, expected):
    part = Part(num_t, stride=stride).double()
    part.set_mean_offset(mu)
    got = part.offsets()
    assert got.dtype == torch.long
    assert got.tolist() == [list(e) for e in expected]


@pytest.mark.parametrize("stride", [1, 2, 3])
@pytest.mark.parametrize("num_t", [1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 24])
def test_offsets_match_reference(num_t, stride):
    g = torch.Generator().manual_seed(10 * num_t + stride)
    mus = [(7, -3), (0, 5), (-4.5, 1.5), (3, 3)]
    mus += [tuple(round(v, 3) for v in (torch.rand(2, generator=g, dtype=F64) * 20 - 10).tolist()) for _ in range(4)]
    for mu in mus:
        part = Part(num_t, stride=stride).double()
        part.set_mean_offset(mu)
        expected = ref_offsets(mu, num_t, stride)
        assert part.offsets().tolist() == [list(e) for e in expected], f"mu={mu}"


# ------------------------------------------------------------------------------------------------
# 3. Pairwise potential
# ------------------------------------------------------------------------------------------------


def test_pairwise_spatial_bins_hand_computed():
    # n = 3, b = 2: bins -1, 0, 1 hold deviations -3..-2, -1..0, 1..2; n = 3, b = 3: -4..-2, -1..1, 2..4.
    part = Part(4, num_bins=3, bin_size=(2, 3)).double()
    with torch.no_grad():
        part.alpha_y.copy_(torch.tensor([100.0, 200.0, 300.0]))
        part.alpha_x.copy_(torch.tensor([1.0, 2.0, 3.0]))
        part.alpha_theta.copy_(torch.tensor([0.0, 0.5, 0.25, 0.125]))
    parent = (0, 10, 10)
    expected_y = {-4: None, -3: 100, -2: 100, -1: 200, 0: 200, 1: 300, 2: 300, 3: None}
    expected_x = {-5: None, -4: 1, -3: 1, -2: 1, -1: 2, 0: 2, 1: 2, 2: 3, 3: 3, 4: 3, 5: None}
    child, par, want = [], [], []
    for dy, ey in expected_y.items():
        for dx, ex in expected_x.items():
            child.append((0, 10 + dy, 10 + dx))
            par.append(parent)
            want.append(-math.inf if ey is None or ex is None else ey + ex)
    got = psi(part, torch.tensor(child), torch.tensor(par))
    assert got.tolist() == want


@pytest.mark.parametrize(
    ("num_t", "b_theta", "expected"),
    [
        (4, 1, [10, 20, 30, 40]),
        (4, 2, [10, 20, 20, 10]),  # d = 0, 3 -> bin 0; d = 1, 2 -> bin 1
        (6, 3, [10, 10, 20, 20, 20, 10]),  # odd b_theta: bin 0 centred on d = 0
        (6, 2, [10, 20, 20, 30, 30, 10]),
    ],
)
def test_pairwise_angle_bins_hand_computed(num_t, b_theta, expected):
    part = Part(num_t, num_bins=1, bin_size=1, angle_bin_size=b_theta).double()
    with torch.no_grad():
        part.alpha_theta.copy_(torch.arange(1, num_t // b_theta + 1, dtype=F64) * 10)
    for tp in range(num_t):  # d is relative: the same for every parent orientation
        child = torch.tensor([((tp + d) % num_t, 3, 3) for d in range(num_t)])
        parent = torch.tensor([(tp, 3, 3)] * num_t)
        assert psi(part, child, parent).tolist() == expected, f"parent t'={tp}"


PAIRWISE_CASES = [
    # (T, stride, num_bins, bin_size, angle_bin_size, mu)
    (4, 1, 3, 1, 1, (2, -1)),
    (4, 1, 3, 2, 2, (1, 2)),
    (4, 2, (5, 3), (3, 2), 1, (3, 1)),
    (6, 1, 3, 3, 2, (2, 0)),
    (6, 1, (1, 5), (2, 1), 3, (0, 2)),
    (8, 2, 5, 1, 2, (-3, 3)),
    (3, 1, 3, 2, 1, (2.5, -0.5)),
]


@pytest.mark.parametrize(("num_t", "stride", "num_bins", "bin_size", "b_theta", "mu"), PAIRWISE_CASES)
def test_pairwise_matches_reference(num_t, stride, num_bins, bin_size, b_theta, mu):
    part = make_part(num_t, stride, num_bins, bin_size, b_theta, mu, seed=num_t + stride)
    ref = RefPair(part, mu, num_t, stride, _pairs(num_bins), _pairs(bin_size), b_theta)
    states = states_of(num_t, 5, 5)
    child = torch.tensor([s for s in states for _ in states])
    parent = torch.tensor([p for _ in states for p in states])
    got = psi(part, child, parent).tolist()
    want = [ref.psi(c, p) for c in states for p in states]
    finite = sum(math.isfinite(v) for v in want)
    assert 0 < finite < len(want)  # both supported and unsupported pairs are exercised
    for c, p, a, b in zip(child.tolist(), parent.tolist(), got, want, strict=True):
        assert (a == b) if math.isinf(b) else abs(a - b) < 1e-12, (c, p, a, b)


# ------------------------------------------------------------------------------------------------
# 4. TreeCRF.score and inference against the reference
# ------------------------------------------------------------------------------------------------

TREE4 = dict(
    names=["torso", "head", "arm", "forearm"], parents=[-1, 0, 0, 2], part_sizes=[(3, 2), (2, 3), (3, 1), (2, 2)]
)
MUS4 = [None, (-2, 0), (1, 2), (3, 1)]


def ref_unaries(crf: TreeCRF, feats: torch.Tensor) -> torch.Tensor:
    maps = []
    for i in range(crf.num_parts):
        bank = crf.filter_bank.bank(i).detach()
        maps.append(ref_correlate(bank, crf.filter_bank.rotators[i].anchor, feats, crf.stride))
    return torch.stack(maps, 1)


def ref_score(crf, refs, phi, pose) -> float:
    total = 0.0
    for i, (t, y, x) in enumerate(pose):
        total += float(phi[i, t, y, x])
        parent = crf.skeleton.parents[i]
        if parent != -1:
            total += refs[i].psi((t, y, x), tuple(pose[parent]))
    return total


@pytest.mark.parametrize("method", ["direct", "fft"])
@pytest.mark.parametrize(("stride", "image"), [(1, (5, 6)), (2, (7, 9))])
def test_score_matches_reference(stride, image, method):
    num_t, num_bins, bin_size = 4, 5, (2, 3)
    sk = Skeleton(**TREE4)
    crf = TreeCRF(sk, 2, num_t, stride, num_bins, bin_size, unary_method=method).double()
    randomize(crf, MUS4, seed=7)
    refs = [None] + [RefPair(crf.parts[i], MUS4[i], num_t, stride, (5, 5), bin_size, 1) for i in range(1, 4)]
    g = torch.Generator().manual_seed(8)
    feats = torch.randn(2, 2, *image, dtype=F64, generator=g)
    phi_ref = ref_unaries(crf, feats)
    gh, gw = phi_ref.shape[-2:]
    assert (gh, gw) == (-(-image[0] // stride), -(-image[1] // stride))
    torch.testing.assert_close(crf.unaries(feats), phi_ref, rtol=1e-12, atol=1e-10)

    limits = torch.tensor([num_t, gh, gw])
    poses = (torch.rand(300, 4, 3, generator=g) * limits).long()
    want = [[ref_score(crf, refs, phi_ref[b], poses[j].tolist()) for j in range(300)] for b in range(2)]
    finite = [j for j in range(300) if math.isfinite(want[0][j])]
    infinite = [j for j in range(300) if not math.isfinite(want[0][j])]
    assert len(finite) >= 5 and len(infinite) >= 2
    chosen = finite[:6] + infinite[:2]
    for j in chosen:
        batch_poses = poses[j].expand(2, 4, 3).contiguous()
        got = crf.score(feats, batch_poses).tolist()
        for b in range(2):
            if math.isfinite(want[b][j]):
                assert abs(got[b] - want[b][j]) < 1e-9, (j, b, got[b], want[b][j])
            else:
                assert got[b] == -math.inf
    # A batch of different poses at once, and an additive unary on top.
    batch_poses = torch.stack([poses[finite[0]], poses[finite[1]]])
    extra = torch.randn(2, 4, num_t, gh, gw, dtype=F64, generator=g)
    got = crf.score(feats, batch_poses, unary=extra).tolist()
    for b in range(2):
        pose = batch_poses[b].tolist()
        bonus = sum(float(extra[b, i, t, y, x]) for i, (t, y, x) in enumerate(pose))
        assert abs(got[b] - (ref_score(crf, refs, phi_ref[b], pose) + bonus)) < 1e-9


@pytest.mark.parametrize(("stride", "image"), [(1, (6, 7)), (2, (9, 8)), (3, (10, 11))])
def test_direct_and_fft_unaries_agree(stride, image):
    sk = Skeleton(names=["a", "b", "c"], parents=[-1, 0, 1], part_sizes=[(4, 3), (5, 2), (2, 4)])
    mus = [None, (3, 0), (2, 1)]
    g = torch.Generator().manual_seed(11)
    feats = torch.randn(2, 3, *image, dtype=F64, generator=g)
    poses = torch.stack(
        [
            torch.randint(0, 6, (2, 3), generator=g),
            torch.randint(0, -(-image[0] // stride), (2, 3), generator=g),
            torch.randint(0, -(-image[1] // stride), (2, 3), generator=g),
        ],
        -1,
    )
    out = {}
    for method in ("direct", "fft"):
        crf = TreeCRF(sk, 3, 6, stride, 7, 2, unary_method=method).double()
        randomize(crf, mus, seed=12)
        out[method] = (crf.unaries(feats), crf.log_partition(feats), crf.score(feats, poses))
    for a, b in zip(out["direct"], out["fft"], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


CHAIN3 = dict(names=["root", "mid", "tip"], parents=[-1, 0, 1], part_sizes=[(2, 2), (3, 1), (2, 3)])


@pytest.mark.parametrize("method", ["direct", "fft"])
@pytest.mark.parametrize(
    ("stride", "image", "num_bins", "bin_size", "b_theta", "mus"),
    [
        (1, (4, 4), 3, 2, 1, [None, (1, 1), (2, 0)]),
        (2, (7, 8), (3, 5), (1, 2), 2, [None, (3, -1), (-2, 2)]),
    ],
)
def test_inference_matches_brute_force(stride, image, num_bins, bin_size, b_theta, mus, method):
    """log Z, marginals and MAP of a 3-part chain against enumeration of every pose with the reference."""
    num_t = 4
    crf = TreeCRF(Skeleton(**CHAIN3), 2, num_t, stride, num_bins, bin_size, b_theta, unary_method=method).double()
    randomize(crf, mus, seed=13)
    g = torch.Generator().manual_seed(14)
    feats = torch.randn(1, 2, *image, dtype=F64, generator=g)
    phi = ref_unaries(crf, feats)[0]  # (K, T, H', W')
    gh, gw = phi.shape[-2:]
    assert gh * gw == 16
    # An additive unary forbidding some states exercises -inf handling.
    extra = torch.randn(1, 3, num_t, gh, gw, dtype=F64, generator=g)
    extra[torch.rand(extra.shape, generator=g) < 0.2] = -math.inf
    phi = phi + extra[0]
    states = states_of(num_t, gh, gw)
    refs = [None] + [
        RefPair(crf.parts[i], mus[i], num_t, stride, _pairs(num_bins), _pairs(bin_size), b_theta) for i in (1, 2)
    ]
    psi1 = torch.tensor([[refs[1].psi(c, p) for p in states] for c in states], dtype=F64)  # [mid, root]
    psi2 = torch.tensor([[refs[2].psi(c, p) for p in states] for c in states], dtype=F64)  # [tip, mid]
    u = phi.reshape(3, -1)
    # joint[r, m, k] = phi_root[r] + phi_mid[m] + psi1[m, r] + phi_tip[k] + psi2[k, m]
    joint = u[0][:, None, None] + u[1][None, :, None] + psi1.T[:, :, None] + u[2][None, None, :] + psi2.T[None]
    log_z = torch.logsumexp(joint.flatten(), 0)
    assert math.isfinite(float(log_z))
    torch.testing.assert_close(crf.log_partition(feats, extra)[0], log_z, rtol=1e-10, atol=1e-10)

    p = torch.softmax(joint.flatten(), 0).reshape(joint.shape)
    marg = torch.stack([p.sum((1, 2)), p.sum((0, 2)), p.sum((0, 1))]).reshape(3, num_t, gh, gw)
    out = crf(feats, extra)
    torch.testing.assert_close(out.log_partition[0], log_z, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out.marginals[0], marg, rtol=1e-8, atol=1e-10)

    best = int(joint.flatten().argmax())
    n = len(states)
    want = [states[best // (n * n)], states[(best // n) % n], states[best % n]]
    assert crf.map(feats, extra)[0].tolist() == [list(s) for s in want]


# ------------------------------------------------------------------------------------------------
# 5. T = 1, stride 1: the unary is a plain 2-D cross-correlation anchored at (0, w // 2)
# ------------------------------------------------------------------------------------------------


def plain_correlation(filt: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """``out[b, y, x] = sum_{c,r,k} filt[c, r, k] * feats[b, c, y + r, x + k - w//2]``, zero outside."""
    _, h, w = filt.shape
    batch, chans, height, width = feats.shape
    out = torch.zeros(batch, height, width, dtype=F64)
    for b in range(batch):
        for y in range(height):
            for x in range(width):
                acc = 0.0
                for c in range(chans):
                    for r in range(h):
                        for k in range(w):
                            py, px = y + r, x + k - w // 2
                            if 0 <= py < height and 0 <= px < width:
                                acc += float(filt[c, r, k]) * float(feats[b, c, py, px])
                out[b, y, x] = acc
    return out


@pytest.mark.parametrize("size", [(3, 2), (2, 3), (1, 1), (4, 1), (2, 4)])
def test_t1_unary_is_plain_correlation(size):
    g = torch.Generator().manual_seed(20)
    feats = torch.randn(2, 2, 5, 6, dtype=F64, generator=g)
    filt = torch.randn(2, *size, dtype=F64, generator=g)
    expected = plain_correlation(filt, feats)
    torch.testing.assert_close(
        oriented_filter_responses(feats, [filt], 1, method="direct")[:, 0, 0], expected, rtol=1e-12, atol=1e-12
    )
    for method in ("direct", "fft"):
        crf = TreeCRF(Skeleton(["p"], [-1], [size]), 2, 1, 1, unary_method=method).double()
        with torch.no_grad():
            crf.filter_bank.filters[0].copy_(filt)
        torch.testing.assert_close(crf.unaries(feats)[:, 0, 0], expected, rtol=1e-10, atol=1e-10, msg=method)


def test_t1_unary_single_pixel_probe():
    # A single bright feature pixel at (2, 3): the response at (y, x) picks the filter tap that reads it,
    # i.e. out[y, x] = filt[2 - y, 3 - x + w//2]. So the anchor tap (0, w//2) responds at (2, 3).
    filt = torch.arange(1.0, 7.0, dtype=F64).view(1, 2, 3)  # [[1, 2, 3], [4, 5, 6]], anchor (0, 1) holds 2
    feats = torch.zeros(1, 1, 5, 6, dtype=F64)
    feats[0, 0, 2, 3] = 1.0
    out = oriented_filter_responses(feats, [filt], 1, method="direct")[0, 0, 0]
    expected = torch.zeros(5, 6, dtype=F64)
    expected[2, 2:5] = torch.tensor([3.0, 2.0, 1.0])
    expected[1, 2:5] = torch.tensor([6.0, 5.0, 4.0])
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# 6. Bad input
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_crf():
    crf = TreeCRF(Skeleton(**CHAIN3), 2, 4, 2, 3, 2, unary_method="direct").double()
    randomize(crf, [None, (1, 0), (1, 1)], seed=30)
    feats = torch.randn(2, 2, 7, 8, dtype=F64, generator=torch.Generator().manual_seed(31))  # grid 4 x 4
    return crf, feats


def good_poses() -> torch.Tensor:
    return torch.tensor([[[0, 1, 1], [1, 2, 1], [2, 2, 2]], [[3, 0, 0], [0, 1, 0], [0, 2, 0]]])


def test_good_poses_accepted(small_crf):
    crf, feats = small_crf
    assert crf.score(feats, good_poses()).shape == (2,)


@pytest.mark.parametrize(
    ("axis", "value", "match"),
    [
        (0, 4, r"has t = 4, outside 0\.\.3"),
        (0, -1, r"has t = -1, outside 0\.\.3"),
        (1, 4, r"has y = 4, outside 0\.\.3"),
        (2, -2, r"has x = -2, outside 0\.\.3"),
        (2, 4, r"has x = 4, outside 0\.\.3"),
    ],
)
def test_poses_out_of_range(small_crf, axis, value, match):
    crf, feats = small_crf
    poses = good_poses()
    poses[1, 2, axis] = value
    with pytest.raises(ValueError, match=match) as info:
        crf.score(feats, poses)
    assert "pose 1, part 2 ('tip')" in str(info.value)


@pytest.mark.parametrize(
    "poses",
    [
        good_poses()[:, :, :2],
        good_poses()[:1],
        good_poses()[:, :2],
        good_poses().reshape(2, 9),
        good_poses()[None],
    ],
)
def test_poses_wrong_shape(small_crf, poses):
    crf, feats = small_crf
    with pytest.raises(ValueError, match=r"poses must have shape \(B, K, 3\)"):
        crf.score(feats, poses)


@pytest.mark.parametrize("dtype", [torch.int32, torch.float64, torch.bool])
def test_poses_wrong_dtype(small_crf, dtype):
    crf, feats = small_crf
    with pytest.raises(ValueError, match="long tensor"):
        crf.score(feats, good_poses().to(dtype))


def test_poses_not_a_tensor(small_crf):
    crf, feats = small_crf
    with pytest.raises(ValueError, match="long tensor"):
        crf.score(feats, good_poses().tolist())


@pytest.mark.parametrize("call", ["forward", "log_partition", "map", "score"])
def test_features_wrong_channels(small_crf, call):
    crf, _ = small_crf
    bad = torch.randn(2, 3, 7, 8, dtype=F64)
    args = (bad, good_poses()) if call == "score" else (bad,)
    with pytest.raises(ValueError, match="features have 3 channels, the model expects 2"):
        getattr(crf, call)(*args)


@pytest.mark.parametrize("bad_value", [math.nan, math.inf, -math.inf])
def test_features_non_finite(small_crf, bad_value):
    crf, feats = small_crf
    bad = feats.clone()
    bad[1, 0, 3, 3] = bad_value
    with pytest.raises(ValueError, match="NaN or infinite"):
        crf.log_partition(bad)


def test_features_wrong_rank_or_dtype(small_crf):
    crf, feats = small_crf
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        crf.log_partition(feats[0])
    with pytest.raises(ValueError, match="float32"):
        crf.log_partition(feats.float())


@pytest.mark.parametrize("shape", [(2, 3, 4, 4, 3), (2, 3, 4, 4), (1, 3, 4, 4, 4), (2, 2, 4, 4, 4), (2, 3, 4, 7, 8)])
def test_additive_unary_wrong_shape(small_crf, shape):
    crf, feats = small_crf
    with pytest.raises(ValueError, match=r"additive unary must have shape .*\(2, 3, 4, 4, 4\)"):
        crf.log_partition(feats, torch.zeros(shape, dtype=F64))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_additive_unary_nan_or_plus_inf(small_crf, bad):
    crf, feats = small_crf
    extra = torch.zeros(2, 3, 4, 4, 4, dtype=F64)
    extra[1] = -math.inf  # -inf forbids states: allowed
    extra[0, 1, 2, 3, 3] = bad
    with pytest.raises(ValueError, match=r"NaN or \+inf"):
        crf.score(feats, good_poses(), extra)
    extra[0, 1, 2, 3, 3] = 0.0
    crf.score(feats, good_poses(), extra)


@pytest.mark.parametrize(
    ("names", "parents", "sizes", "match"),
    [
        (["a", "b"], [-1, -1], [(2, 2), (2, 2)], r"exactly one root .*found 2"),
        (["a", "b"], [1, 0], [(2, 2), (2, 2)], r"exactly one root .*found 0"),
        (["a", "b", "c"], [-1, 2, 1], [(2, 2)] * 3, r"\['b', 'c'\].*cycle"),
        (["a", "b", "c", "d"], [-1, 0, 3, 2], [(2, 2)] * 4, r"\['c', 'd'\].*cycle"),
        (["a", "b", "a"], [-1, 0, 0], [(2, 2)] * 3, r"unique.*\['a'\]"),
        (["a", "b"], [-1, 0], [(2, 2), (0, 3)], r"part 1 \('b'\).*positive"),
        (["a", "b"], [-1, 0], [(2, -1), (2, 3)], r"part 0 \('a'\).*positive"),
        (["a", "b"], [-1, 1], [(2, 2), (2, 2)], "own parent"),
        (["a", "b"], [-1, 5], [(2, 2), (2, 2)], r"parent 5, outside 0\.\.1"),
        (["a", "b"], [-1], [(2, 2), (2, 2)], "one entry per part"),
    ],
)
def test_bad_skeleton(names, parents, sizes, match):
    with pytest.raises(ValueError, match=match):
        Skeleton(names, parents, sizes)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(num_bins=4), "odd"),
        (dict(num_bins=(3, 2)), "odd"),
        (dict(num_bins=0), "odd"),
        (dict(angle_bin_size=3), r"angle_bin_size \(3\) must divide num_orientations \(4\)"),
        (dict(angle_bin_size=0), "must divide"),
        (dict(bin_size=0), "bin_size must be positive"),
    ],
)
def test_bad_part(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Part(4, **kwargs)
    with pytest.raises(ValueError, match=match):
        TreeCRF(Skeleton(**CHAIN3), 1, 4, **kwargs)
