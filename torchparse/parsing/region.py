"""Region models (the paper's sections 3-4): parse maps, per-image colour models, label images.

From a soft parse (the marginals of a TreeCRF) of one image, each part gets a *parse map*
``p_i(x, y)`` (eq. 7): the probability that the part covers the pixel, the marginals correlated
with the part's rotated rectangle. The parse maps weight colour histograms of the part and of its
background (eqs. 8-9), learned for this very image; left/right symmetric parts share one model.
A pixel's *label image* value is the likelihood-ratio test ``P(fg_i(im)) > P(bg_i(im))`` (or the
log-ratio itself), the features of the region-based model.

Convention:
    Images are RGB, ``(B, 3, H, W)``, uint8 or values in ``[0, 255]``. Parse maps and label images
    are ``(B, K, H, W)`` and ``(B, G, H, W)`` on the same pixel grid; a state ``(t, y, x)`` of the
    CRF places the part's anchor at pixel ``(stride * y, stride * x)`` (see :class:`~torchparse.TreeCRF`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..caching import Cache, clear_caches
from ..core.crf import TreeCRF
from ..core.skeleton import Skeleton
from ..unary.filters import fast_length
from ..unary.rotation import FilterRotator

__all__ = [
    "ColourModels",
    "ColourSettings",
    "clear_caches",
    "colour_codes",
    "colour_models",
    "label_images",
    "parse_maps",
    "part_groups",
    "part_masks",
    "rectangle_masks",
]


def rectangle_masks(
    size: tuple[int, int], num_orientations: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> Tensor:
    """A solid ``(h, w)`` rectangle rotated like a part's filter to every orientation: ``(T, Hc, Wc)``
    with values in ``[0, 1]``, anchored as :class:`~torchparse.unary.rotation.FilterRotator` says.

    Examples:
        >>> from torchparse.parsing.region import rectangle_masks
        >>> masks = rectangle_masks((5, 3), num_orientations=4)
        >>> masks.shape, masks.sum((1, 2)).tolist()  # the 15 pixels of the rectangle at every angle
        (torch.Size([4, 9, 9]), [15.0, 15.0, 15.0, 15.0])
        >>> masks[0, 4:, 3:6].tolist() == [[1.0] * 3] * 5  # orientation 0: from the anchor (4, 4) downwards
        True
    """
    rotator = FilterRotator(size, num_orientations).to(device)
    ones = torch.ones(1, *rotator.size, dtype=dtype, device=device)
    # the bilinear splat of a solid rectangle: 1 inside, fractional along the rotated border
    return rotator(ones)[:, 0].clamp(0.0, 1.0)


def part_masks(crf: TreeCRF) -> list[Tensor]:
    """Each part's rectangle (its filter's footprint) at every orientation: ``K`` tensors
    ``(T, Hc, Wc)`` with values in ``[0, 1]``, anchored at ``crf.filter_bank.rotators[i].anchor``.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.parsing.region import part_masks
        >>> crf = tp.TreeCRF(tp.Skeleton(["torso", "head"], [-1, 0], [(5, 3), (3, 3)]), 1, num_orientations=4)
        >>> [tuple(m.shape) for m in part_masks(crf)], [r.anchor for r in crf.filter_bank.rotators]
        ([(4, 9, 9), (4, 5, 5)], [(4, 4), (2, 2)])
    """
    like = crf.filter_bank.filters[0]
    rotators = crf.filter_bank.rotators
    return [rectangle_masks(rot.size, crf.num_orientations, like.dtype, like.device) for rot in rotators]


def parse_maps(marginals: Tensor, crf: TreeCRF, image_size: tuple[int, int]) -> Tensor:
    """Eq. 7: ``p_i(x, y) = sum_l P(l_i = l | I) s_i^l(x, y)``, the expected coverage of each part.

    Args:
        marginals: ``(B, K, T, H', W')`` part marginals on the CRF's state grid.
        crf: the model the marginals come from (its parts' sizes, orientations and stride).
        image_size: ``(H, W)`` of the output.

    Returns:
        ``(B, K, H, W)`` with values in ``[0, 1]``: each marginal scattered through the part's
        rotated rectangles (a convolution by FFT, summed over orientations; no sampling).

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> crf = tp.TreeCRF(tp.Skeleton(["torso", "head"], [-1, 0], [(5, 3), (3, 3)]), 1, 4, stride=2)
        >>> marginals = torch.zeros(1, 2, 4, 6, 5)
        >>> marginals[0, :, 0, 1, 2] = 1.0  # both parts surely at t = 0 with the anchor on pixel (2, 4)
        >>> maps = tp.parse_maps(marginals, crf, image_size=(12, 10))
        >>> maps.shape, maps.sum((2, 3)).round().tolist(), (maps[0, 0] > 0.5).any(1).nonzero().flatten().tolist()
        (torch.Size([1, 2, 12, 10]), [[15.0, 9.0]], [2, 3, 4, 5, 6])
    """
    if marginals.dim() != 5 or marginals.shape[1:3] != (crf.num_parts, crf.num_orientations):
        raise ValueError(
            f"marginals must be (B, K={crf.num_parts}, T={crf.num_orientations}, H', W'), got {tuple(marginals.shape)}"
        )
    height, width = image_size
    step = crf.stride
    # Each part is painted on the smallest circular grid that holds its rectangles without wrapping
    # (the masks' spectra, read once per orientation, are what this is bound by); parts whose
    # grids coincide are painted together.
    groups: dict[tuple[int, int], list[int]] = {}
    rotators = crf.filter_bank.rotators
    for i, rot in enumerate(rotators):
        reach = -(-max(rot.canvas_size) // step)
        groups.setdefault(tuple(fast_length(n + reach) for n in marginals.shape[-2:]), []).append(i)
    num_t, dtype, device = crf.num_orientations, marginals.dtype, marginals.device

    def masks(i: int) -> Tensor:
        # the rotated rectangles depend on the part alone, their spectra on the grid too: kept
        # apart, so that a photo of a new size computes the spectra alone
        key = (rotators[i].size, num_t, dtype, device)
        return crf.cache.get(("rectangle masks", i), lambda: rectangle_masks(*key), key=key)

    maps: list[Tensor] = [marginals] * crf.num_parts
    for size, members in groups.items():
        # a run of consecutive parts is a view, not a copy
        run = members == list(range(members[0], members[0] + len(members)))
        chosen = marginals[:, members[0] : members[-1] + 1] if run else marginals[:, members]
        kept = crf.cache, ("mask spectra", members[0])  # a slot per run's first part: at most K
        sizes = tuple(rotators[i].size for i in members)
        painted = _painted(chosen, sizes, step, size, kept, lambda m=members: [masks(i) for i in m])
        for j, i in enumerate(members):
            ay, ax = rotators[i].anchor
            # painted[y + ay, x + ax] covers image pixel (y, x); pad if the grid stops short of the image
            pad = (0, max(0, ax + width - painted.shape[-1]), 0, max(0, ay + height - painted.shape[-2]))
            maps[i] = F.pad(painted[:, j], pad)[:, ay : ay + height, ax : ax + width]
    return torch.stack(maps, 1).clamp(0.0, 1.0)


def _painted(
    marginals: Tensor,
    sizes: tuple,
    step: int,
    size: tuple[int, int],
    kept: tuple[Cache, tuple],
    masks: Callable[[], list[Tensor]],
) -> Tensor:
    """Marginals ``(B, K, T, H', W')`` scattered through their parts' rectangles (``sizes``, each
    ``(h, w)``; ``masks()``: their :func:`rectangle_masks`) on the circular grid ``size`` =
    ``(P, Q)``: ``(B, K, s*P, s*Q)``, anchors at the origin. The rectangles' spectra depend on
    nothing learned: they are kept in ``kept``, a cache (the model's) and its slot, for the next
    call on the same grid.

    Polyphase: pixel ``(s*u + a, s*v + b)`` sees the marginals convolved with the mask's ``(a, b)``
    phase ``mask[s*m + a, s*n + b]``, so every transform runs on the state grid, not the ``s^2``
    larger image.
    """
    batch, parts, num_t = marginals.shape[:3]
    spectrum = torch.fft.rfft2(marginals, s=size)  # (B, K, T, P, Q')
    cache, slot = kept
    masks = cache.get(  # (T, K, s*s, P, Q')
        slot,
        lambda: _mask_spectra(masks(), step, size),
        key=(sizes, num_t, step, size, marginals.dtype, marginals.device),
    )
    # the sum over orientations in place, one orientation at a time (memory-bound on the masks'
    # spectra; a batched product per frequency is slower, with a permuted copy of the spectrum)
    phases = spectrum[:, :, 0, None] * masks[0]  # (B, K, s*s, P, Q')
    for t in range(1, num_t):
        phases.addcmul_(spectrum[:, :, t, None], masks[t])
    painted = torch.fft.irfft2(phases, s=size).view(batch, parts, step, step, *size)
    return painted.permute(0, 1, 4, 2, 5, 3).reshape(batch, parts, size[0] * step, size[1] * step)


def _mask_spectra(masks: list[Tensor], step: int, size: tuple[int, int]) -> Tensor:
    """Spectra of the polyphase components of every part's rectangles ``masks`` (each
    ``(T, Hc, Wc)``): ``(T, K, s*s, P, Q//2 + 1)``."""
    spectra = []
    with torch.no_grad():
        for mask in masks:
            phases = [mask[:, a::step, b::step] for a in range(step) for b in range(step)]
            spectra.append(torch.stack([torch.fft.rfft2(p, s=size) for p in phases], 1))  # (T, s*s, P, Q')
        return torch.stack(spectra, 1).contiguous()


def part_groups(skeleton: Skeleton) -> list[int]:
    """The colour model of each part: ``K`` indices into ``G`` groups, numbered in part order;
    the two parts of a symmetric pair share one group.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.parsing.region import part_groups
        >>> part_groups(tp.Skeleton.human10())  # left and right limbs share a colour model: G = 6
        [0, 1, 2, 3, 2, 3, 4, 5, 4, 5]
    """
    partner = {a: b for a, b in skeleton.symmetric_pairs} | {b: a for a, b in skeleton.symmetric_pairs}
    groups: list[int] = []
    for i in range(len(skeleton)):
        j = partner.get(i, i)
        groups.append(groups[j] if j < i else max(groups, default=-1) + 1)
    return groups


@dataclass
class ColourSettings:
    """How colour models are built and turned into label images.

    Attributes:
        bins: histogram bins per RGB channel (``bins ** 3`` colours).
        prior: pseudo-pixels distributed like the image's own (Laplace-smoothed) colour
            histogram, added to every histogram: colours with little evidence get a ratio near 1.
        soft: label images hold the clipped log-likelihood ratio (default) instead of the paper's
            binary test; on PARSE training images (edge-model parses, not the test split) the
            soft ratio separates each part from the rest of the image better (0.90 vs 0.79
            standard deviations between the mean inside and outside the true part).
        clip: the log-ratio's range ``[-clip, clip]`` for ``soft``.

    Examples:
        >>> import torchparse as tp
        >>> tp.ColourSettings(bins=4)
        ColourSettings(bins=4, prior=20.0, soft=True, clip=4.0)
        >>> tp.ColourSettings(bins=0)
        Traceback (most recent call last):
            ...
        ValueError: colour bins per channel must be in 1..64, got 0
    """

    bins: int = 8
    prior: float = 20.0
    soft: bool = True
    clip: float = 4.0

    def __post_init__(self) -> None:
        if not 1 <= self.bins <= 64:
            raise ValueError(f"colour bins per channel must be in 1..64, got {self.bins}")
        if not self.prior > 0:
            raise ValueError(f"the colour prior must be positive, got {self.prior}")
        if not self.clip > 0:
            raise ValueError(f"the log-ratio clip must be positive, got {self.clip}")

    def to_dict(self) -> dict:
        """Plain-data form (for checkpoints).

        Examples:
            >>> import torchparse as tp
            >>> settings = tp.ColourSettings(bins=4, soft=False)
            >>> settings.to_dict()
            {'bins': 4, 'prior': 20.0, 'soft': False, 'clip': 4.0}
            >>> tp.ColourSettings(**settings.to_dict()) == settings
            True
        """
        return asdict(self)


def colour_codes(images: Tensor, bins: int) -> Tensor:
    """Quantised colour of every pixel: ``(B, 3, H, W)`` RGB in ``[0, 255]`` -> long ``(B, H, W)``
    in ``0 .. bins**3 - 1``.

    Examples:
        >>> import torch
        >>> from torchparse.parsing.region import colour_codes
        >>> rgb = torch.tensor([0, 128, 255]).view(1, 3, 1, 1)  # one pixel: levels 0, 4 and 7 of 8
        >>> colour_codes(rgb, bins=8).tolist()  # (0 * 8 + 4) * 8 + 7
        [[[39]]]
        >>> colour_codes(torch.zeros(2, 3, 5, 4, dtype=torch.uint8), bins=8).shape
        torch.Size([2, 5, 4])
    """
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be RGB (B, 3, H, W), got {tuple(images.shape)}")
    levels = (images.to(torch.float32).clamp(0, 255) * (bins / 256.0)).long().clamp_(0, bins - 1)
    return (levels[:, 0] * bins + levels[:, 1]) * bins + levels[:, 2]


@dataclass
class ColourModels:
    """Per-image colour histograms (eqs. 8-9) of ``G`` part groups.

    Attributes:
        foreground: ``(B, G, bins**3)`` ``P(fg_g(k))``, each row summing to 1.
        background: ``(B, G, bins**3)`` ``P(bg_g(k))``.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.parsing.region import colour_codes, colour_models, label_images
        >>> rgb = torch.zeros(1, 3, 4, 4)
        >>> rgb[:, 0, :, :2] = 255  # left half red, right half black
        >>> codes, settings = colour_codes(rgb, bins=2), tp.ColourSettings(bins=2)
        >>> models = colour_models(codes, rgb[:, :1] / 255, groups=[0], settings=settings)  # a part on the red
        >>> models.foreground.shape, bool(torch.allclose(models.background.sum(2), torch.ones(1, 1)))
        (torch.Size([1, 1, 8]), True)
        >>> bool(models.foreground[0, 0, 4] > models.background[0, 0, 4])  # red (code 4) is the part's colour
        True
    """

    foreground: Tensor
    background: Tensor

    def log_ratio(self, codes: Tensor) -> Tensor:
        """``log P(fg_g(im)) - log P(bg_g(im))`` at every pixel: ``(B, H, W)`` codes -> ``(B, G, H, W)``.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.parsing.region import colour_codes, colour_models, label_images
            >>> rgb = torch.zeros(1, 3, 4, 4)
            >>> rgb[:, 0, :, :2] = 255  # left half red, right half black
            >>> codes, settings = colour_codes(rgb, bins=2), tp.ColourSettings(bins=2)
            >>> models = colour_models(codes, rgb[:, :1] / 255, groups=[0], settings=settings)  # a part on the red
            >>> ratio = models.log_ratio(codes)
            >>> ratio.shape, (ratio[0, 0, 0] > 0).tolist()  # the part's colour on the left
            (torch.Size([1, 1, 4, 4]), [True, True, False, False])
        """
        table = self.foreground.log() - self.background.log()
        flat = codes.flatten(1)[:, None].expand(-1, table.shape[1], -1)
        return table.gather(2, flat).view(*table.shape[:2], *codes.shape[1:])


def colour_models(
    codes: Tensor, maps: Tensor, groups: Sequence[int], settings: ColourSettings, valid: Tensor | None = None
) -> ColourModels:
    """Weighted colour histograms of every part group and its background (eqs. 8-9).

    Args:
        codes: ``(B, H, W)`` colour codes (:func:`colour_codes`).
        maps: ``(B, K, H, W)`` parse maps; part ``i`` counts for group ``groups[i]``.
        groups: ``K`` group indices (:func:`part_groups`).
        settings: bins and prior.
        valid: optional ``(B, H, W)`` bool, the pixels that belong to each image (padding excluded).

    Returns:
        :class:`ColourModels`; the foreground of a group weights pixels by the sum of its parts'
        parse maps, the background by the sum of ``1 - p_i``.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.parsing.region import colour_codes, colour_models, label_images
        >>> rgb = torch.zeros(1, 3, 4, 4)
        >>> rgb[:, 0, :, :2] = 255  # left half red, right half black
        >>> codes, settings = colour_codes(rgb, bins=2), tp.ColourSettings(bins=2)
        >>> models = colour_models(codes, rgb[:, :1] / 255, groups=[0], settings=settings)  # a part on the red
        >>> models.foreground.shape, models.background.shape  # (B, G, bins**3)
        (torch.Size([1, 1, 8]), torch.Size([1, 1, 8]))
        >>> int(models.foreground[0, 0].argmax()), int(models.background[0, 0].argmax())  # red, black
        (4, 0)
    """
    if maps.dim() != 4 or maps.shape[0] != codes.shape[0] or maps.shape[2:] != codes.shape[1:]:
        raise ValueError(f"parse maps {tuple(maps.shape)} do not match colour codes {tuple(codes.shape)}")
    if len(groups) != maps.shape[1]:
        raise ValueError(f"{len(groups)} groups given for {maps.shape[1]} parts")
    num_groups, colours = max(groups) + 1, settings.bins**3
    weight = torch.ones_like(maps[:, :1]) if valid is None else valid[:, None].to(maps.dtype)
    fg, bg = _group_sums(maps * weight, groups, num_groups), _group_sums((1 - maps) * weight, groups, num_groups)
    flat = codes.flatten(1)[:, None].expand(-1, num_groups, -1)

    def histogram(w: Tensor) -> Tensor:
        return w.new_zeros(w.shape[0], num_groups, colours).scatter_add_(2, flat, w.flatten(2))

    # Both histograms shrink towards the image's own colour distribution (Laplace-smoothed), so a
    # colour with little evidence either way gets a ratio near 1, not a verdict made by the prior.
    whole = histogram(weight.expand(-1, num_groups, -1, -1))
    image = (whole + 1.0) / (whole.sum(2, keepdim=True) + colours)

    def posterior(w: Tensor) -> Tensor:
        counts = histogram(w) + settings.prior * image
        return counts / counts.sum(2, keepdim=True)

    return ColourModels(posterior(fg), posterior(bg))


def _group_sums(maps: Tensor, groups: Sequence[int], num_groups: int) -> Tensor:
    """``(B, K, H, W)`` summed over the parts of each group, in part order: ``(B, G, H, W)``.
    Slices, not an index tensor, which would be copied from the host to the maps' device on
    every call."""
    sums: list[Tensor | None] = [None] * num_groups
    for part, group in enumerate(groups):
        one = maps[:, part]
        sums[group] = one if sums[group] is None else sums[group] + one
    return torch.stack([maps.new_zeros(maps.shape[2:]).expand_as(maps[:, 0]) if s is None else s for s in sums], 1)


def label_images(codes: Tensor, models: ColourModels, settings: ColourSettings, valid: Tensor | None = None) -> Tensor:
    """The region features: ``(B, G, H, W)``, 1 where ``P(fg_g) > P(bg_g)`` else 0 (or, with
    ``settings.soft``, the log-ratio clipped to ``[-clip, clip]``); 0 outside ``valid`` pixels.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.parsing.region import colour_codes, colour_models, label_images
        >>> rgb = torch.zeros(1, 3, 4, 4)
        >>> rgb[:, 0, :, :2] = 255  # left half red, right half black
        >>> codes, settings = colour_codes(rgb, bins=2), tp.ColourSettings(bins=2)
        >>> models = colour_models(codes, rgb[:, :1] / 255, groups=[0], settings=settings)  # a part on the red
        >>> label_images(codes, models, tp.ColourSettings(bins=2, soft=False))[0, 0, 0].tolist()
        [1.0, 1.0, 0.0, 0.0]
        >>> soft = label_images(codes, models, settings, valid=torch.ones(1, 4, 4, dtype=torch.bool))
        >>> soft.shape, bool(torch.equal(soft > 0, label_images(codes, models, tp.ColourSettings(2, soft=False)) > 0))
        (torch.Size([1, 1, 4, 4]), True)
    """
    ratio = models.log_ratio(codes)
    labels = ratio.clamp(-settings.clip, settings.clip) if settings.soft else (ratio > 0).to(ratio.dtype)
    return labels if valid is None else labels * valid[:, None].to(labels.dtype)
