"""Training the whole pipeline from Python (torchparse.learning.train_pipeline): a working parser
from one call, the same weights as the command line for the same settings, a resumed run equal to
a straight one, and the settings saved by earlier runs read back and resumed."""

from __future__ import annotations

import json
import shlex
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import torchparse.learning.learn as learn
from torchparse.cli import train_main
from torchparse.cli.train import _resumed_config, options_config
from torchparse.learning import (
    DataConfig,
    ModelConfig,
    PipelineConfig,
    RegionConfig,
    SettingsError,
    TrainConfig,
    TrainingInterruptedError,
    load_checkpoint,
    read_checkpoint,
    saved_config,
    train_pipeline,
)
from torchparse.learning.pipeline import _initial_edge_model, edge_model_of
from torchparse.learning.sources import load_split
from torchparse.parsing.parser import IterativeParser, load_parser

REPO = Path(__file__).resolve().parents[1]
PEOPLE_RUN = REPO / "checkpoints" / "people-lspet10k"

TINY_OPTIONS = ["--train-images", "4", "--test-images", "2", "--image-size", "48", "40", "--orientations", "4"]
TINY_OPTIONS += ["--epochs", "1", "--batch-size", "2", "--region-epochs", "1", "--iterations", "1", "--seed", "3"]


def tiny(out: Path, **changes) -> PipelineConfig:
    """The settings of ``TINY_OPTIONS``, built in Python: 2 steps of each model."""
    config = PipelineConfig(
        DataConfig(train_images=4, test_images=2, image_size=(48, 40)),
        model=ModelConfig(orientations=4),
        training=TrainConfig(epochs=1, batch_size=2, seed=3),
        region=RegionConfig(epochs=1, iterations=1),
        out=str(out),
    )
    return replace(config, **changes)


def weights(path: Path) -> dict[str, torch.Tensor]:
    model, _ = load_checkpoint(path)
    return model.state_dict()


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


def test_one_call_trains_a_working_parser_and_reports(tmp_path):
    result = train_pipeline(tiny(tmp_path / "run"))
    parser = result.model
    assert isinstance(parser, IterativeParser) and parser.iterations == 1
    assert len(result.edge_history) == 1 and len(result.region_history) == 1
    assert all(np.isfinite(result.edge_history + result.region_history))
    assert result.split == "test" and result.metrics_images == 2 and len(result.metrics) == 2
    saved = json.loads((tmp_path / "run" / "test_metrics.json").read_text())
    assert [m["iteration"] for m in saved] == [0, 1]
    image = np.random.default_rng(0).integers(0, 256, (48, 40, 3), dtype=np.uint8)
    results = parser([image])
    assert len(results) == 2 and results[-1].map_joints.shape == (1, 14, 2)
    assert bool(torch.isfinite(torch.as_tensor(results[-1].map_joints)).all())
    reloaded = load_parser(tmp_path / "run" / "model.pt")  # what it returns is what it saved
    assert_same_weights(parser.region_model.state_dict(), reloaded.region_model.state_dict())


def test_the_command_line_is_the_python_call(tmp_path):
    assert options_config([*TINY_OPTIONS, "--out", str(tmp_path / "cli")]) == tiny(tmp_path / "cli")
    assert train_main([*TINY_OPTIONS, "--out", str(tmp_path / "cli")]) == 0
    train_pipeline(tiny(tmp_path / "python"))
    for name in ("edge.pt", "model.pt"):
        assert_same_weights(weights(tmp_path / "cli" / name), weights(tmp_path / "python" / name))
    cli, python = (read_checkpoint(tmp_path / run / "model.pt")["run_config"] for run in ("cli", "python"))
    assert {**cli, "out": None} == {**python, "out": None}


def test_a_run_started_from_another_runs_edge_model_keeps_its_weights_and_geometry(tmp_path):
    first = tiny(tmp_path / "first", region=RegionConfig(epochs=0))
    train_pipeline(first)
    start = tmp_path / "first" / "edge.pt"
    trained, _ = load_checkpoint(start)
    config = replace(first, model=replace(first.model, init=str(start)))
    begun = _initial_edge_model(config, load_split(config, "train"), 1)
    assert_same_weights(begun.state_dict(), trained.state_dict())  # its very weights, before any step
    other_poses = replace(first.data, train_images=3)  # a geometry fit on these would differ
    more = train_pipeline(
        replace(first, data=other_poses, out=str(tmp_path / "more"), model=replace(first.model, init=str(start)))
    )
    fresh = train_pipeline(replace(first, data=other_poses, out=str(tmp_path / "fresh")))
    assert fresh.model.config() != trained.config()  # so keeping the start's geometry is seen
    assert more.model.config() == trained.config()
    changed = [n for n, w in more.model.state_dict().items() if not torch.equal(w, trained.state_dict()[n])]
    assert changed, "one more epoch from the start left every weight as it was"
    assert options_config(["--init", str(start)]).model.init == str(start)


def test_a_start_checkpoint_of_other_settings_or_no_edge_model_is_refused(tmp_path):
    first = tiny(tmp_path / "first")
    train_pipeline(first)
    with pytest.raises(SettingsError, match=r"init.*trained with.*orientations.*4, not 6"):
        start = str(tmp_path / "first" / "edge.pt")
        train_pipeline(tiny(tmp_path / "b", model=ModelConfig(orientations=6, init=start)))
    assert not (tmp_path / "b" / "edge.pt").exists()
    with pytest.raises(SettingsError, match=r"init.*model.pt holds a RegionModel, not an edge model"):
        pipeline = str(tmp_path / "first" / "model.pt")
        train_pipeline(tiny(tmp_path / "c", model=ModelConfig(orientations=4, init=pipeline)))
    with pytest.raises(SettingsError, match=r"no-such\.pt"):
        train_pipeline(tiny(tmp_path / "d", model=ModelConfig(orientations=4, init=str(tmp_path / "no-such.pt"))))


def test_the_command_line_defaults_are_the_configs():
    assert options_config([]) == PipelineConfig()
    assert PipelineConfig().training == TrainConfig() and PipelineConfig().region.colour == RegionConfig().colour


@pytest.mark.parametrize("stop_at_step", [1, 3])  # inside the edge model's epoch, inside the region model's
def test_a_run_stopped_inside_an_epoch_resumes_to_the_straight_weights(tmp_path, monkeypatch, stop_at_step):
    train_pipeline(tiny(tmp_path / "straight"))

    class StopAt(learn._StopRequested):
        steps = 0

        @property
        def requested(self):  # read once per step, after it
            StopAt.steps += 1
            return StopAt.steps >= stop_at_step

        @requested.setter
        def requested(self, value):
            pass

    monkeypatch.setattr(learn, "_StopRequested", StopAt)
    with pytest.raises(TrainingInterruptedError, match="after batch 1 of 2 in epoch 1"):
        train_pipeline(tiny(tmp_path / "stopped"))
    monkeypatch.undo()
    stopped = "edge.pt" if stop_at_step == 1 else "model.pt"
    assert read_checkpoint(tmp_path / "stopped" / stopped)["partial"]["batches"] == 1
    with pytest.raises(SettingsError, match="already holds a run"):
        train_pipeline(tiny(tmp_path / "stopped"))
    with pytest.raises(SettingsError, match=r"resume: the run in .* was started with training.epochs 1, not 2"):
        train_pipeline(tiny(tmp_path / "stopped", resume=True, training=TrainConfig(epochs=2, batch_size=2, seed=3)))
    stopped_at, stop_at_step = stop_at_step, 100  # count the steps of the resumed run, stopping none
    StopAt.steps = 0
    monkeypatch.setattr(learn, "_StopRequested", StopAt)
    result = train_pipeline(tiny(tmp_path / "stopped", resume=True))
    assert StopAt.steps == 4 - stopped_at  # of the 2 + 2 steps, only those after the stop
    for name in ("edge.pt", "model.pt"):
        assert_same_weights(weights(tmp_path / "straight" / name), weights(tmp_path / "stopped" / name))
    assert len(result.edge_history) == 1 and result.metrics is not None


def test_settings_are_checked_and_named_before_any_work(tmp_path):
    config = tiny(tmp_path, model=ModelConfig(stride=0), region=RegionConfig(folds=1))
    with pytest.raises(SettingsError, match=r"model.stride must be >= 1, got 0; region.folds must be 0"):
        train_pipeline(config)
    with pytest.raises(SettingsError, match=r"continues the run .* deletes it"):
        train_pipeline(tiny(tmp_path, resume=True, overwrite=True))
    with pytest.raises(SettingsError, match="resume: no run to continue"):
        train_pipeline(tiny(tmp_path / "none", resume=True))
    assert not list(tmp_path.iterdir())


# -- the settings saved by earlier runs --------------------------------------------------------------


def _recipe_command() -> list[str]:
    """The options of the ``train.py`` command that the people run's README gives."""
    text = (PEOPLE_RUN / "README.md").read_text()
    block = text.split("```bash\n", 1)[1].split("```", 1)[0].replace("\\\n", " ")
    words = shlex.split(block.splitlines()[0])
    assert words[:2] == [".venv/bin/python", "train.py"], words
    return words[2:]


@pytest.mark.skipif(not (PEOPLE_RUN / "edge.pt").exists(), reason="the people run's checkpoint is not here")
def test_the_checkpoint_of_a_run_saved_earlier_reads_back_and_resumes(tmp_path):
    saved = read_checkpoint(PEOPLE_RUN / "edge.pt")
    config = saved_config(PEOPLE_RUN)
    assert config.to_dict() == {**saved["run_config"], "colour_clip": 4.0, "init": None, "out": str(PEOPLE_RUN)}
    assert config.data.extra == ("lsp=../shared/data/lsp-train@900", "lspet=../shared/data/lspet@10000")
    assert config.region_training() == TrainConfig(2, 8, 0.02, 1e-3, "adam", 0, "cosine")
    assert config.training == TrainConfig(**saved["train_config"])
    assert config.augment is not None and (config.augment.rotation, config.augment.scale) == (15.0, 1.2)
    command = options_config(_recipe_command())
    assert command.settings_differ(config) == []  # the README's command makes these very settings
    resumed = _resumed_config(config, options_config(["--resume", "--out", str(PEOPLE_RUN)]), {"resume", "out"})
    resumed.check()
    assert resumed.resume and resumed.settings_differ(config) == []  # what train_pipeline asks of a resume
    model, _ = load_checkpoint(PEOPLE_RUN / "edge.pt")  # the settings describe the saved model
    rebuilt = edge_model_of(resumed, model.geometry, resumed.features.edge_features().channels)
    rebuilt.load_state_dict(model.state_dict())
    assert rebuilt.config() == model.config()


def test_settings_saved_before_a_setting_existed_take_its_default():
    older = {"dataset": "parse", "root": "PARSE", "epochs": 4, "features": "edges", "image_size": [112, 96]}
    config = PipelineConfig.from_dict(older)
    assert config.training.schedule == "constant" and config.region.lr is None and config.data.crop_margin is None
    assert config.augment is None and config.training.epochs == 4
    assert PipelineConfig.from_dict(config.to_dict()) == config


def test_the_usage_page_trains_the_pipeline_in_python(tmp_path, monkeypatch):
    """The Python example of docs/usage.md runs as written (in a scratch folder)."""
    import doctest

    page = (REPO / "docs" / "usage.md").read_text()
    section = page.split("## The whole pipeline, trained in Python", 1)[1].split("\n## ", 1)[0]
    example = section.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    test = doctest.DocTestParser().get_doctest(example, {}, "usage.md", "docs/usage.md", 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    runner.run(test)
    assert runner.failures == 0 and runner.tries == 7
    assert (tmp_path / "runs" / "tiny" / "model.pt").exists()


def test_the_shipped_models_settings_read_back_unchanged():
    from torchparse.parsing.pretrained import PRETRAINED, pretrained_checkpoint

    for name in PRETRAINED:
        saved = pretrained_checkpoint(name)["run_config"]
        flat = PipelineConfig.from_dict(saved).to_dict()
        assert {key: flat[key] for key in saved} == saved, name
