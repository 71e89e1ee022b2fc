"""Out-of-fold training inputs of the region model (torchparse.learning.stacking) and the inputs of
every re-parse (region_data with iterations)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchparse.data import MirroredDataset, SyntheticFigures
from torchparse.learning.learn import Prepared, TrainConfig, load_checkpoint, prepare, subset, train
from torchparse.learning.stacking import assign_folds, out_of_fold_region_data, source_name
from torchparse.parsing.model import PoseModel, RegionModel
from torchparse.parsing.parser import IterativeParser, region_data
from torchparse.parsing.pose import PartTree, fit_geometry
from torchparse.unary.features import EdgeFeatures

FEATURES = EdgeFeatures(blur=1.0)


def _data(count: int = 6, seed: int = 3) -> Prepared:
    figures = MirroredDataset(SyntheticFigures(count, seed=seed, image_size=(40, 36), clutter=2))
    return prepare(list(figures), FEATURES, keep_images=True)


def _random_edge_model(data: Prepared, seed: int) -> PoseModel:
    """A stand-in for a trained edge model: fitted geometry, seeded random filters (so that each
    fold's model parses differently and a parse betrays which model made it)."""
    tree = PartTree.human10()
    edge = PoseModel(tree, fit_geometry(tree, data.joints, data.labelled, 4, 4), 4, 4)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in edge.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    return edge


def _parser(edge: PoseModel, iterations: int = 2) -> IterativeParser:
    return IterativeParser(edge, RegionModel(edge), iterations, FEATURES)


def test_an_image_and_its_mirror_share_a_fold_and_folds_are_balanced():
    names = [f"im{i:04d}.jpg" for i in range(7)]
    names += [n + "#mirror" for n in names]
    fold = assign_folds(names, 3, seed=1)
    for i in range(7):
        assert fold[i] == fold[i + 7]
    assert sorted(np.bincount(fold[:7]).tolist()) == [2, 2, 3]
    np.testing.assert_array_equal(fold, assign_folds(names, 3, seed=1))
    assert not np.array_equal(
        [assign_folds(names, 3, seed=s)[:7].tolist() for s in range(4)], [fold[:7].tolist()] * 4
    ), "the seed should change the folds"
    assert source_name("a.jpg#mirror") == "a.jpg" == source_name("a.jpg")


@pytest.mark.parametrize("folds", [1, 0, 8])
def test_impossible_fold_counts_are_refused(folds):
    with pytest.raises(ValueError, match=r"folds must be in 2\.\.7"):
        assign_folds([f"{i}" for i in range(7)], folds)


def _recording_trainers(seen: dict):
    def train_edge(fold: int, part: Prepared) -> PoseModel:
        seen.setdefault(("edge", fold), set()).update(source_name(n) for n in part.names)
        return _random_edge_model(part, seed=100 + fold)

    def train_region(fold: int, model: RegionModel, part: Prepared) -> None:
        seen.setdefault(("region", fold), set()).update(source_name(n) for n in part.names)
        assert part.edge_unaries is not None and len(part.edge_unaries) == len(part)
        g = torch.Generator().manual_seed(200 + fold)
        with torch.no_grad():
            for p in model.crf.parameters():
                p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)

    return train_edge, train_region


@pytest.mark.parametrize("iterations", [1, 2])
def test_out_of_fold_inputs_never_come_from_a_model_that_saw_the_image(iterations):
    data = _data()
    fold_of = assign_folds(data.names, 3, seed=0)
    seen: dict = {}
    parsers: dict = {}

    def make_parser(edge):
        parser = _parser(edge, iterations)
        parsers[len(parsers)] = parser
        return parser

    train_edge, train_region = _recording_trainers(seen)
    out = out_of_fold_region_data(data, fold_of, train_edge, train_region, make_parser, iterations, batch_size=4)
    assert len(out) == iterations * len(data)
    assert out.edge_unaries is not None
    held = {f: {source_name(n) for n, k in zip(data.names, fold_of, strict=True) if k == f} for f in range(3)}
    for (_, fold), names in seen.items():
        assert not names & held[fold], f"fold {fold}'s models trained on its held-out images"
    assert (("region", 0) in seen) == (iterations > 1)

    # Each output example is exactly what its own fold's pipeline gives, and not another fold's.
    by_name = {}
    for i, name in enumerate(out.names):
        by_name.setdefault(name, []).append(i)
    for j, name in enumerate(data.names):
        own = int(fold_of[j])
        other = (own + 1) % 3
        expected = region_data(parsers[own], subset(data, [j]), 1, iterations, with_edge_unaries=True)
        wrong = region_data(parsers[other], subset(data, [j]), 1, iterations, with_edge_unaries=True)
        assert len(by_name[name]) == iterations
        for m, i in enumerate(by_name[name]):
            torch.testing.assert_close(out.features[i], expected.features[m])
            torch.testing.assert_close(out.edge_unaries[i], expected.edge_unaries[m])
            assert not torch.allclose(out.features[i][FEATURES.channels :], wrong.features[m][FEATURES.channels :])
        assert not torch.allclose(out.edge_unaries[by_name[name][0]], wrong.edge_unaries[0])


def test_the_inputs_of_every_reparse_are_the_label_images_the_parser_reads():
    data = _data(3)
    parser = _parser(_random_edge_model(data, seed=5), iterations=3)
    with torch.no_grad():
        for p in parser.region_model.crf.parameters():
            p.add_(0.2 * torch.randn_like(p))
    inputs = region_data(parser, data, batch_size=2, iterations=3, with_edge_unaries=True)
    assert len(inputs) == 3 * len(data)
    for j in range(len(data)):
        feats = data.features[j][None]
        rgb = torch.from_numpy(data.images[j]).permute(2, 0, 1)[None]
        results = parser.parse_features(feats, rgb, [data.sizes[j]], iterations=3)
        phi = parser.edge_model.crf.unaries(feats)
        for m in range(3):
            given = inputs.features[m * len(data) + j]
            torch.testing.assert_close(given, torch.cat([feats, results[m + 1].label_images], 1)[0])
            torch.testing.assert_close(inputs.edge_unaries[m * len(data) + j], phi[0])
        # the re-parses differ, so a loop that trained on the first one's inputs only would be caught
        first, third = inputs.features[j], inputs.features[2 * len(data) + j]
        assert not torch.allclose(first[FEATURES.channels :], third[FEATURES.channels :])
    assert not any(f.is_inference() for f in inputs.features)


def test_given_edge_unaries_replace_the_region_models_own():
    data = _data(2)
    parser = _parser(_random_edge_model(data, seed=1), iterations=1)
    region = parser.region_model.double()
    inputs = region_data(parser, data, batch_size=4, with_edge_unaries=True)
    feats = torch.stack(inputs.features).double()
    poses, known = region.encode(inputs.joints, inputs.labelled, inputs.sizes)
    own = torch.stack(inputs.edge_unaries).double()
    same = region.nll(feats, poses, inputs.sizes, known=known, edge_unaries=own)
    torch.testing.assert_close(same, region.nll(feats, poses, inputs.sizes, known=known))
    other = region.nll(feats, poses, inputs.sizes, known=known, edge_unaries=own * 0.5)
    assert not torch.allclose(other, same)
    with pytest.raises(ValueError, match="edge_unaries are an input of a region model"):
        parser.edge_model.nll(feats[:, : FEATURES.channels].float(), poses, inputs.sizes, edge_unaries=own.float())


def test_training_reads_the_given_edge_unaries():
    data = _data(2)
    parser = _parser(_random_edge_model(data, seed=2), iterations=1)
    inputs = region_data(parser, data, batch_size=4, with_edge_unaries=True)
    weights = []
    for scale in (1.0, 3.0):
        scaled = Prepared(
            inputs.features,
            inputs.joints,
            inputs.labelled,
            inputs.names,
            edge_unaries=[u * scale for u in inputs.edge_unaries],
        )
        region = RegionModel(_random_edge_model(data, seed=2))
        train(region, scaled, TrainConfig(epochs=1, batch_size=2, lr=0.05))
        weights.append(region.edge_weight.detach().clone())
    assert not torch.allclose(weights[0], weights[1])


def test_train_script_stacks_out_of_fold_reports_on_validation_and_resumes_the_folds(tmp_path, capsys):
    from torchparse.cli import train_main

    out = tmp_path / "run"
    args = ["--out", str(out), "--epochs", "1", "--region-epochs", "1", "--train-images", "8", "--test-images", "4"]
    args += ["--image-size", "80", "64", "--orientations", "4", "--folds", "2", "--validation", "3"]
    assert train_main(args) == 0
    printed = capsys.readouterr().out
    assert "synthetic validation (3 images)" in printed and "Iter 2" in printed
    assert (out / "validation_metrics.json").exists() and not (out / "test_metrics.json").exists()
    fold_files = [out / "folds" / f"{kind}-{f}.pt" for kind in ("edge", "region") for f in (0, 1)]
    stamps = [p.stat().st_mtime_ns for p in fold_files]
    final, _ = load_checkpoint(out / "edge.pt")
    for path in fold_files:  # the final edge model's geometry, and as many steps as the final models
        model, saved = load_checkpoint(path)
        assert saved["epoch"] == 2 and saved["train_config"]["epochs"] == 2
        geometry = (model.edge_model if isinstance(model, RegionModel) else model).geometry
        assert geometry.to_dict() == final.geometry.to_dict()
    first = json.loads((out / "validation_metrics.json").read_text())
    assert "synthetic cross-validation (5 training images, 2 folds)" in printed
    assert train_main([*args, "--resume"]) == 0  # finished fold models are read back, not trained again
    assert [p.stat().st_mtime_ns for p in fold_files] == stamps
    assert json.loads((out / "validation_metrics.json").read_text()) == first

    from torchparse.cli import export_main

    for given, expected in ((["--iterations", "1"], 1), ([], 2)):
        assert export_main([str(out / "model.pt"), str(tmp_path / "shipped.pt"), *given]) == 0
        shipped = torch.load(tmp_path / "shipped.pt", weights_only=True)
        assert IterativeParser.from_checkpoint(shipped).iterations == expected
    with pytest.raises(SystemExit, match="--iterations must be >= 0"):
        export_main([str(out / "model.pt"), str(tmp_path / "x.pt"), "--iterations", "-1"])


def test_validation_images_are_the_end_of_the_training_split():
    from torchparse.cli import RunConfig, UsageError, load_split

    config = RunConfig(train_images=7, validation=2, image_size=(48, 40))
    train_part = load_split(config, "train")
    held = load_split(config, "validation")
    everything = load_split(RunConfig(train_images=7, image_size=(48, 40)), "train")
    assert everything.names == train_part.names + held.names and len(held) == 2
    with pytest.raises(UsageError, match="--validation 7: the training split has 7 images"):
        load_split(RunConfig(train_images=7, validation=7, image_size=(48, 40)), "validation")
