"""Iterative parsing (the paper's Fig. 3): an edge-based parse, then region-based re-parses.

``IterativeParser`` runs the edge model Theta^e on an image, turns its soft parse into colour
models of every part and the background for this very image, and re-parses with the region model
Theta^r on the resulting label images, as many times as asked. Every iteration's distribution
P(L | I) is returned: log Z, marginals, the MAP pose, samples, parse maps and label images.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from torch.profiler import record_function

from ..core.distribution import PoseDistribution
from ..core.repulsion import Repulsion
from ..data.prepared import Prepared, pad_batch, tracked_batches
from ..unary.features import EdgeFeatures
from .checkpoint import load_checkpoint
from .model import PoseModel, RegionModel
from .region import colour_codes, colour_models, label_images
from .result import ParseResult, shown_parse_maps
from .scales import PersonParse, ScaleParse, ScaleSearch, figure_height

__all__ = ["IterativeParser", "ParseResult", "evaluate_parser", "load_parser", "region_data", "shown_parse_maps"]

logger = logging.getLogger(__name__)

# :meth:`IterativeParser.forward` warns about an image taller than LARGE_IMAGE times the model's
# figure height (a 4000 x 3000 photo is 20 or more times it) or whose longer side is under
# SMALL_IMAGE times it: at its own scale such an image cannot be parsed well. The PARSE photos
# (93 to 524 pixels tall) lie between the two for both shipped models.
LARGE_IMAGE = 4.0
SMALL_IMAGE = 0.5


def _to_chw(image: np.ndarray | Tensor) -> Tensor:
    array = image.cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"images must be RGB (H, W, 3), got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(
            f"images must be uint8 RGB (0..255), got {array.dtype} (read files with torchparse.data.read_rgb)"
        )
    return torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)


class IterativeParser(nn.Module):
    """The whole pipeline: an edge parse followed by ``iterations`` region re-parses.

    Args:
        edge_model: Theta^e.
        region_model: Theta^r (trained on label images from the edge model's parses); its own
            ``edge_model`` supplies the edge responses, so normally it is ``edge_model``.
        iterations: default number of region re-parses (the paper: 1-2).
        features: the edge features both models were trained on.
        repulsion: when given, every iteration's most likely pose keeps the tree's symmetric
            limbs apart (:func:`~torchparse.repelled_argmax`; build one with
            :meth:`PoseModel.repulsion`); ``None``: the plain MAP. Marginals, samples, log Z
            and entropy are the tree's own either way.
        mirror_test: average the edge model's responses with those of the mirror image
            (:meth:`PoseModel.mirror_averaged_responses`) in every iteration; about twice the
            cost of the edge responses.

    Convention:
        Images are RGB uint8 ``(H, W, 3)`` (NumPy or torch); a batch is a list (sizes may differ,
        each image's distribution is its own). Keypoints are ``(x, y)`` pixels, 0-based.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> parser = tp.pretrained("parse")  # the shipped 10-part human
        >>> results = parser([SyntheticFigures(1, image_size=(150, 120))[0].image])  # one RGB uint8 image
        >>> len(results), results[-1].joints.shape, results[-1].parse_maps.shape  # edge parse + 1 re-parse
        (2, (1, 14, 2), torch.Size([1, 10, 150, 120]))
    """

    def __init__(
        self,
        edge_model: PoseModel,
        region_model: RegionModel,
        iterations: int = 2,
        features: EdgeFeatures | None = None,
        repulsion: Repulsion | None = None,
        mirror_test: bool = False,
    ) -> None:
        super().__init__()
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if repulsion is not None and len(repulsion.lengths) != len(edge_model.tree.names):
            raise ValueError(
                f"the repulsion has {len(repulsion.lengths)} part lengths, the models {len(edge_model.tree.names)} "
                "parts"
            )
        if region_model.tree.to_dict() != edge_model.tree.to_dict():
            raise ValueError("the edge and region models have different part trees")
        self.edge_model = edge_model
        self.region_model = region_model
        self.iterations = iterations
        self.features = features or EdgeFeatures()
        self.repulsion = repulsion
        self.mirror_test = bool(mirror_test)

    # -- inputs ------------------------------------------------------------------------------------

    def prepare(self, images: Sequence[np.ndarray | Tensor]) -> tuple[Tensor, Tensor, list[tuple[int, int]]]:
        """Edge features ``(B, C_e, H, W)``, RGB ``(B, 3, H, W)`` and sizes of a list of images.

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.data import SyntheticFigures
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> model = parser.edge_model
            >>> images = [e.image for e in SyntheticFigures(2, image_size=(24, 20), part_tree=model.tree)]
            >>> features, rgb, sizes = parser.prepare([images[0], images[1][:16]])  # padded to the largest
            >>> features.shape, rgb.shape, rgb.dtype, sizes
            (torch.Size([2, 1, 24, 20]), torch.Size([2, 3, 24, 20]), torch.uint8, [(24, 20), (16, 20)])
        """
        if len(images) == 0:
            raise ValueError("no images to parse")
        rgb = [_to_chw(im) for im in images]
        for i, im in enumerate(rgb):
            self.check_size(tuple(im.shape[-2:]), f"image {i}")
        feats = pad_batch([self.features(im) for im in images])
        return feats, pad_batch(rgb), [tuple(im.shape[-2:]) for im in rgb]

    def check_size(self, size: tuple[int, int], name: str = "the image") -> None:
        """Refuse an image of ``size`` ``(H, W)`` that the model's parts do not fit in
        (``ValueError``, its message starting with ``name``, naming the image's size, the smallest
        size the model parses and the person height it was trained at).

        Examples:
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> parser.check_size((24, 20))  # fits: nothing happens
            >>> try:
            ...     parser.check_size((3, 3), "photo.png")
            ... except ValueError as err:
            ...     print(str(err)[:51])
            photo.png is 3 x 3 pixels, smaller than the model's
        """
        lengths, widths = zip(*self.edge_model.geometry.part_sizes, strict=True)
        if max(size) < max(lengths) or min(size) < max(widths):
            raise ValueError(
                f"{name} is {size[0]} x {size[1]} pixels, smaller than the model's parts: it parses images of at "
                f"least {max(lengths)} pixels on the longer side and {max(widths)} on the shorter (its longest part "
                f"is {max(lengths)} pixels long, its widest {max(widths)} wide), and it was trained on people about "
                f"{self.figure_height:.0f} pixels tall: enlarge the image so that the person is about that tall"
            )

    @property
    def figure_height(self) -> float:
        """The height in pixels of the people the model parses best: its own figure
        (:func:`~torchparse.figure_height` of the edge model), the scale it was trained at."""
        return figure_height(self.edge_model.tree, self.edge_model.geometry)

    def _warn_off_scale(self, sizes: Sequence[tuple[int, int]]) -> None:
        """Log a warning for each image far from the model's scale: parsed at its own scale, it
        gives joints that mean little (a clump in a large photo, parts outside a small one)."""
        figure = self.figure_height
        for i, (height, width) in enumerate(sizes):
            if height > LARGE_IMAGE * figure:
                logger.warning(
                    "image %d is %d x %d pixels, %.0f times the height of the people the model was trained on "
                    "(about %.0f pixels), and is parsed at its own scale: a person filling it is far larger than "
                    "any the model knows (its joints come out in a clump) and the parse costs time and memory with "
                    "the image's area. Parse it over scales with torchparse.ScaleSearch (parser.search_scales(image), "
                    "as `python -m torchparse parse` does), or shrink it so that the person is about %.0f pixels tall",
                    i,
                    height,
                    width,
                    height / figure,
                    figure,
                    figure,
                )
            elif max(height, width) < SMALL_IMAGE * figure:
                logger.warning(
                    "image %d is %d x %d pixels, less than half the height of the people the model was trained on "
                    "(about %.0f pixels): its parts reach outside the picture, and joints may lie outside it; "
                    "enlarge it so that the person is about %.0f pixels tall",
                    i,
                    height,
                    width,
                    figure,
                    figure,
                )

    def edge_responses(self, edge_features: Tensor, own: Tensor | None = None) -> Tensor:
        """The edge model's filter responses ``(B, K, T, H', W')`` to prepared edge features, as
        every iteration reads them (mirror-averaged with ``mirror_test``); ``own``: the edge
        model's plain :meth:`~PoseModel.responses` to them, when already computed."""
        if self.mirror_test:
            return self.edge_model.mirror_averaged_responses(edge_features, own)
        return self.edge_model.responses(edge_features) if own is None else own

    def region_features(
        self,
        edge_features: Tensor,
        rgb: Tensor,
        sizes: Sequence[tuple[int, int]],
        marginals: Tensor,
        model: PoseModel,
        maps: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Label images ``(B, G, H, W)`` from ``model``'s marginals, and the region model's input
        ``(B, C_e + G, H, W)`` (edge features then label images). ``maps``: the parse maps of those
        marginals ``(B, K, H, W)`` when already computed.

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.data import SyntheticFigures
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> model = parser.edge_model
            >>> images = [e.image for e in SyntheticFigures(2, image_size=(24, 20), part_tree=model.tree)]
            >>> features, rgb, sizes = parser.prepare(images)
            >>> marginals = model.posterior(features, sizes).marginals  # the edge model's soft parse
            >>> labels, region_input = parser.region_features(features, rgb, sizes, marginals, model)
            >>> labels.shape, region_input.shape  # G = 2 label images; C_e + G = 3 channels
            (torch.Size([2, 2, 24, 20]), torch.Size([2, 3, 24, 20]))
        """
        height, width = edge_features.shape[-2:]
        valid = _valid_mask(sizes, (height, width), edge_features.device)
        if maps is None:
            maps = model.parse_maps(marginals, (height, width))
        codes = colour_codes(rgb.to(edge_features.device), self.region_model.colour.bins)
        colour = self.region_model.colour
        models = colour_models(codes, maps, self.region_model.groups, colour, valid)
        labels = label_images(codes, models, colour, valid).to(edge_features.dtype)
        return labels, torch.cat([edge_features, labels], 1)

    # -- parsing -----------------------------------------------------------------------------------

    @torch.inference_mode()
    def forward(
        self,
        images: Sequence[np.ndarray | Tensor],
        iterations: int | None = None,
        num_samples: int = 0,
        joints: np.ndarray | None = None,
        labelled: np.ndarray | None = None,
        generator: torch.Generator | None = None,
    ) -> list[ParseResult]:
        """Parse a batch of images; one :class:`ParseResult` per iteration, edge model first.

        Each image is parsed at its own scale, as the model was trained: people about
        :attr:`figure_height` pixels tall. An image taller than ``LARGE_IMAGE`` (4) times that,
        or whose longer side is under ``SMALL_IMAGE`` (half) of it, is parsed all the same with
        a warning logged that says what to do (:class:`~torchparse.ScaleSearch` for a large photo,
        which ``python -m torchparse parse`` runs for photos over 2.5 times it); an image smaller
        than the parts is refused (:meth:`check_size`).

        Args:
            images: ``B`` RGB uint8 images ``(H, W, 3)``.
            iterations: region re-parses (default: ``self.iterations``).
            num_samples: poses to draw from each iteration's P(L | I).
            joints: optional ground-truth joints ``(B, J, 2)``, for ``log_prob``.
            labelled: with ``joints``, which of them are labelled ``(B, J)``.
            generator: random source for the samples (on the models' device).

        Examples:
            >>> import numpy as np
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> image, truth = np.zeros((24, 20, 3), np.uint8), np.array([[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]])
            >>> results = parser([image], num_samples=3, joints=truth, generator=torch.Generator().manual_seed(0))
            >>> len(results), results[-1].samples.shape, bool(torch.isfinite(results[-1].log_prob).all())
            (2, torch.Size([3, 1, 2, 3]), True)
        """
        feats, rgb, sizes = self.prepare(images)
        self._warn_off_scale(sizes)
        device, dtype = self.edge_model.device, self.edge_model.dtype
        return self.parse_features(
            feats.to(device, dtype), rgb.to(device), sizes, iterations, num_samples, joints, labelled, generator
        )

    @torch.inference_mode()
    def parse_features(
        self,
        edge_features: Tensor,
        rgb: Tensor,
        sizes: Sequence[tuple[int, int]],
        iterations: int | None = None,
        num_samples: int = 0,
        joints: np.ndarray | None = None,
        labelled: np.ndarray | None = None,
        generator: torch.Generator | None = None,
        edge_responses: Tensor | None = None,
    ) -> list[ParseResult]:
        """:meth:`forward` on prepared inputs: edge features ``(B, C_e, H, W)``, RGB ``(B, 3, H, W)``;
        ``edge_responses``: the edge model's filter responses to these features ``(B, K, T, H', W')``
        (:meth:`edge_responses`), when already computed.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.data import SyntheticFigures
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> model = parser.edge_model
            >>> images = [e.image for e in SyntheticFigures(2, image_size=(24, 20), part_tree=model.tree)]
            >>> results = parser.parse_features(*parser.prepare(images), iterations=0)  # the edge parse only
            >>> len(results), bool(torch.allclose(results[0].log_partition, parser(images)[0].log_partition))
            (1, True)
        """
        iterations = self.iterations if iterations is None else iterations
        truth = None if joints is None else self.edge_model.encode(joints, labelled, sizes)
        model: PoseModel = self.edge_model
        # The frozen edge responses serve every iteration: the edge pass and each region pass.
        with record_function("torchparse.unaries"):
            edge_phi = self.edge_responses(edge_features) if edge_responses is None else edge_responses
            phi = model.with_support(edge_phi, sizes, tuple(edge_features.shape[-2:]))
        labels = None
        valid = _valid_mask(sizes, tuple(edge_features.shape[-2:]), edge_features.device)
        results = []
        for iteration in range(iterations + 1):
            posterior = model.crf.distribution(phi)
            maps = _ParseMaps(posterior, model, valid)
            results.append(self._result(iteration, model, posterior, maps, labels, num_samples, truth, generator))
            if iteration == iterations:
                break  # the final marginals when first read (a pose alone needs no downward pass)
            with record_function("torchparse.sum_product"):
                marginals = posterior.marginals
            coverage = maps()  # timed as its own stage
            with record_function("torchparse.colour_models"):
                labels, region_input = self.region_features(edge_features, rgb, sizes, marginals, model, coverage)
            model = self.region_model
            shared = edge_phi if self.region_model.edge_model is self.edge_model else None
            with record_function("torchparse.unaries"):
                # computed from checked inputs: no scan for NaN (a device read-back on a GPU)
                phi = model.unaries(region_input, sizes, edge_unaries=shared, check_values=False)
        return results

    def search_scales(
        self,
        image: np.ndarray,
        person_height: float | None = None,
        heights: tuple[float, float] = (0.1, 1.0),
        reparse_scales: int | None = 1,
        **options,
    ) -> ScaleParse:
        """Parse one photo of any size with the person's height a latent variable:
        ``ScaleSearch(self, heights, reparse_scales=reparse_scales)(image, person_height,
        **options)`` (see :class:`~torchparse.ScaleSearch`; ``options``: ``iterations``,
        ``num_samples``, ``generator``, ``joints``, ``labelled``, ``entropy``); a
        :class:`~torchparse.ScaleParse` of a batch of one, everything in the photo's pixels.

        Examples:
            >>> import numpy as np
            >>> import torchparse as tp
            >>> found = tp.pretrained("people").search_scales(np.zeros((300, 200, 3), np.uint8), iterations=0)
            >>> found.joints.shape, found.scale_posterior.shape[-1] == len(found.person_heights)
            ((1, 14, 2), True)
        """
        return ScaleSearch(self, heights, reparse_scales=reparse_scales)(image, person_height, **options)

    def find_people(
        self,
        image: np.ndarray,
        max_people: int | None = None,
        heights: tuple[float, float] = (0.1, 1.0),
        reparse_scales: int | None = 1,
        **options,
    ) -> list[PersonParse]:
        """Every person of one photo, each parsed in its own region at its own scale, best first:
        ``ScaleSearch(self, heights, reparse_scales=reparse_scales).people(image, max_people,
        **options)`` (see :meth:`~torchparse.ScaleSearch.people`; ``options``: ``threshold``,
        ``overlap``, ``containment``, ``person_height``, ``iterations``, ``num_samples``,
        ``generator``, ``entropy``, ``region_margin``, ``candidates``); ``max_people=1`` is
        :meth:`search_scales`'s single best figure.

        Examples:
            >>> import numpy as np
            >>> from torchparse.testing import toy_parser
            >>> photo = np.zeros((40, 60, 3), np.uint8)
            >>> photo[10:21, 10:14] = photo[16:27, 40:44] = 255  # two bright bars: two toy figures
            >>> people = toy_parser(filters=1.0).find_people(photo, person_height=10.0, threshold=10.0, iterations=0)
            >>> len(people), [round(float(p.box[0] + p.box[2]) / 2) for p in people]  # the boxes' centres
            (2, [12, 42])
        """
        return ScaleSearch(self, heights, reparse_scales=reparse_scales).people(image, max_people, **options)

    def _result(self, iteration, model, posterior, maps, labels, num_samples, truth, generator) -> ParseResult:
        samples = None
        if num_samples:
            with record_function("torchparse.samples"):
                samples = posterior.sample(num_samples, generator)
        log_prob = None
        if truth is not None:
            log_prob = -model.nll_unaries(posterior.unaries, truth[0], truth[1], posterior.log_partition)
        return ParseResult(iteration, posterior, model, maps.inside, labels, samples, log_prob, self.repulsion)

    # -- plain-data form ---------------------------------------------------------------------------

    def checkpoint(self) -> dict:
        """Everything needed to rebuild the parser, for ``torch.save`` (loadable ``weights_only``).

        Examples:
            >>> import io
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> sorted(parser.checkpoint()), parser.checkpoint()["parser"]
            (['model_config', 'parser', 'state_dict'], {'iterations': 1, 'features': {'kind': 'edges', 'blur': 0.0}})
            >>> buffer = io.BytesIO()
            >>> torch.save(parser.checkpoint(), buffer)
            >>> sorted(torch.load(io.BytesIO(buffer.getvalue()), weights_only=True)["model_config"])
            ['colour', 'edge', 'kind']
        """
        settings = {"iterations": self.iterations, "features": self.features.to_dict()}
        if self.repulsion is not None:
            rep = self.repulsion
            settings["repulsion"] = {"weight": rep.weight, "reach": rep.reach, "exclusion": rep.exclusion}
        if self.mirror_test:
            settings["mirror_test"] = True
        return {
            "model_config": self.region_model.config(),
            "state_dict": self.region_model.state_dict(),
            "parser": settings,
        }

    @classmethod
    def from_checkpoint(cls, checkpoint: dict) -> IterativeParser:
        """Rebuild from a dict written by :meth:`checkpoint` (or a region checkpoint of ``train.py``).

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_parser
            >>> parser = toy_parser()
            >>> model = parser.edge_model
            >>> clone = tp.IterativeParser.from_checkpoint(parser.checkpoint())
            >>> clone.iterations, clone.features, clone.region_model.config() == parser.region_model.config()
            (1, EdgeFeatures(kind='edges', blur=0.0), True)
            >>> clone.edge_model is clone.region_model.edge_model  # the region model's frozen edge model serves both
            True
        """
        region = RegionModel.from_config(checkpoint["model_config"])
        region.load_state_dict(checkpoint["state_dict"])
        return cls._around(region, checkpoint)

    @classmethod
    def _around(cls, region: RegionModel, checkpoint: dict) -> IterativeParser:
        """The parser of a region model already built from ``checkpoint``, with its settings."""
        settings = checkpoint.get("parser", {})
        features = EdgeFeatures(**settings.get("features", {}))
        repulsion = settings.get("repulsion")
        repulsion = None if repulsion is None else region.edge_model.repulsion(**repulsion)
        iterations, mirror_test = int(settings.get("iterations", 2)), bool(settings.get("mirror_test", False))
        return cls(region.edge_model, region, iterations, features, repulsion, mirror_test)


class _ParseMaps:
    """The parse maps of one iteration's marginals (``posterior``'s), computed once: ``maps()`` as
    the colour models need them, ``maps.inside()`` zeroed outside each image."""

    def __init__(self, posterior: PoseDistribution, model: PoseModel, valid: Tensor) -> None:
        self.posterior, self.model, self.valid = posterior, model, valid
        self.maps: Tensor | None = None

    def __call__(self) -> Tensor:
        if self.maps is None:
            marginals = self.posterior.marginals
            with record_function("torchparse.parse_maps"):
                self.maps = self.model.parse_maps(marginals, tuple(self.valid.shape[-2:]))
        return self.maps

    def inside(self) -> Tensor:
        return self() * self.valid[:, None]


def _valid_mask(sizes: Sequence[tuple[int, int]], shape: tuple[int, int], device: torch.device) -> Tensor:
    rows = torch.arange(shape[0], device=device)
    cols = torch.arange(shape[1], device=device)
    return torch.stack([(rows[:, None] < h) & (cols[None] < w) for h, w in sizes])


def load_parser(path: str | Path, map_location: str | torch.device = "cpu") -> IterativeParser:
    """An :class:`IterativeParser` from a pipeline checkpoint (``train.py``'s ``model.pt``).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torchparse as tp
        >>> from torchparse.parsing.checkpoint import save_checkpoint
        >>> from torchparse.testing import toy_parser
        >>> parser = toy_parser()
        >>> model = parser.edge_model
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     save_checkpoint(Path(folder) / "model.pt", parser.checkpoint())
        ...     loaded = tp.load_parser(Path(folder) / "model.pt")
        >>> type(loaded).__name__, loaded.iterations, loaded.region_model.config() == parser.region_model.config()
        ('IterativeParser', 1, True)
    """
    model, checkpoint = load_checkpoint(path, map_location)
    if not isinstance(model, RegionModel):
        raise ValueError(f"{path} holds an edge model only, not the iterative pipeline (train it with region epochs)")
    return IterativeParser._around(model, checkpoint)  # the model is built once


def _images_of(data: Prepared) -> list[np.ndarray]:
    if data.images is None:
        raise ValueError("these prepared examples carry no images (prepare them with keep_images=True)")
    return data.images


def _batch(edge: PoseModel, data: Prepared, images: list[np.ndarray], index: list[int]):
    """Padded edge features ``(B, C_e, H, W)``, RGB ``(B, 3, H, W)`` and sizes of examples ``index``."""
    feats = pad_batch([data.features[i] for i in index]).to(edge.device, edge.dtype)
    rgb = pad_batch([_to_chw(images[i]) for i in index]).to(edge.device)
    return feats, rgb, [data.size(i) for i in index]


def region_data(
    parser: IterativeParser,
    data: Prepared,
    batch_size: int = 8,
    iterations: int = 1,
    with_edge_unaries: bool = False,
    progress: Callable | None = None,
) -> Prepared:
    """Training inputs of the region model: for each example and each re-parse ``m = 1 ..
    iterations``, its edge features followed by the label images that re-parse ``m`` reads,
    learned from the edge model's parse (``m = 1``) and then from the region model's own parses
    (``m > 1``), never from the ground truth, so that training sees what a new image gives.

    Args:
        parser: the pipeline that parses the examples (for ``iterations > 1`` its region model
            must be trained already).
        data: the examples, with their images.
        iterations: how many re-parses to collect inputs of.
        with_edge_unaries: also keep the parser's edge responses ``phi^e`` of every example
            (``Prepared.edge_unaries``, ``(K, T, h', w')``, one tensor shared by an example's
            iterations), so that a region model trained on them reads these responses instead of
            computing its own edge model's (out-of-fold training, :mod:`torchparse.learning.stacking`).
        progress: an optional wrapper of the batches (``progress(iterable, total, desc)``).

    Returns:
        ``iterations * N`` examples, iteration by iteration (all examples' first re-parse, then
        all their second one, ...).

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.data.prepared import prepare
        >>> from torchparse.parsing.parser import region_data
        >>> from torchparse.testing import toy_parser
        >>> parser = toy_parser()
        >>> model = parser.edge_model
        >>> data = prepare(list(SyntheticFigures(3, image_size=(24, 20), part_tree=model.tree)), parser.features, True)
        >>> inputs = region_data(parser, data, iterations=1, with_edge_unaries=True)
        >>> len(inputs), inputs.features[0].shape, inputs.edge_unaries[0].shape  # C_e + G channels; (K, T, h', w')
        (3, torch.Size([3, 24, 20]), torch.Size([2, 4, 12, 10]))
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    images = _images_of(data)
    edge = parser.edge_model
    features: list[list[Tensor]] = [[] for _ in range(iterations)]
    responses: list[Tensor] = []
    for index in tracked_batches(data, batch_size, progress, "label images"):
        feats, rgb, sizes = _batch(edge, data, images, index)
        results = parser.parse_features(feats, rgb, sizes, iterations)
        for m, result in enumerate(results[1:]):
            region_input = torch.cat([feats, result.label_images], 1)
            # a clone outside inference mode: training saves these inputs for its backward pass
            features[m].extend(region_input[b, :, :h, :w].clone().cpu() for b, (h, w) in enumerate(sizes))
        if with_edge_unaries:
            with torch.no_grad():
                phi = edge.responses(feats)
            for b, (h, w) in enumerate(sizes):
                grid_h, grid_w = edge.grid_size(h, w)
                responses.append(phi[b, :, :, :grid_h, :grid_w].clone().cpu())
    return Prepared(
        [f for per_iteration in features for f in per_iteration],
        np.concatenate([data.joints] * iterations),
        np.concatenate([data.labelled] * iterations),
        list(data.names) * iterations,
        list(images) * iterations,
        edge_unaries=responses * iterations if with_edge_unaries else None,
    )


@torch.inference_mode()
def evaluate_parser(
    parser: IterativeParser,
    data: Prepared,
    batch_size: int = 8,
    progress: Callable | None = None,
    on_final: Callable[[ParseResult, list[int]], None] | None = None,
) -> list[dict]:
    """MAP keypoints and ``log P(L_gt | I)`` of every example at every iteration (``progress``: an
    optional wrapper of the batches, ``progress(iterable, total, desc)``; ``on_final``: called with
    each batch's final :class:`ParseResult` and the indices of its examples, e.g. to draw samples
    of its posterior).

    Returns:
        One dict per iteration: ``{"joints": (N, J, 2), "log_prob": (N,)}`` (``-inf`` for a
        ground-truth pose outside the model's support).

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.data.prepared import prepare
        >>> from torchparse.parsing.parser import evaluate_parser
        >>> from torchparse.testing import toy_parser
        >>> parser = toy_parser()
        >>> model = parser.edge_model
        >>> data = prepare(list(SyntheticFigures(3, image_size=(24, 20), part_tree=model.tree)), parser.features, True)
        >>> scores = evaluate_parser(parser, data)
        >>> len(scores), scores[0]["joints"].shape, scores[-1]["log_prob"].shape  # edge parse, then 1 re-parse
        (2, (3, 3, 2), (3,))
    """
    images = _images_of(data)
    per_iteration: list[dict[str, list]] = [{"joints": [], "log_prob": []} for _ in range(parser.iterations + 1)]
    edge = parser.edge_model
    for index in tracked_batches(data, batch_size, progress, "parsing"):
        feats, rgb, sizes = _batch(edge, data, images, index)
        results = parser.parse_features(feats, rgb, sizes, joints=data.joints[index], labelled=data.labelled[index])
        for store, result in zip(per_iteration, results, strict=True):
            store["joints"].append(result.map_joints)
            store["log_prob"].append(result.log_prob.cpu().numpy())
        if on_final is not None:
            on_final(results[-1], list(index))
    return [{key: np.concatenate(value) for key, value in store.items()} for store in per_iteration]
