"""`lasernet train`: config loading and overrides, the loop's outputs (CSV, checkpoints, validation rows),
the learning-rate schedule, exact resume, the CLI, and that the CLI's parser module does not import torch."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import model_export.train as train_module
from model_export.checkpoint import load_checkpoint
from model_export.network import LaserNet
from model_export.train import TrainError, parameter_digest, run_cli, train
from model_export.train_cli import add_train_command, main
from model_export.train_config import (
    ConfigError,
    TrainConfig,
    config_to_toml,
    load_train_config,
    parse_override,
)
from service.nms import NmsMode
from service.sensor import default_sensor_model
from tests.model_export.tiny_training import TINY_TRAINING

TINY = [*TINY_TRAINING, "batch_size=2", "augment.max_shift=2"]


def _tiny(out: Path, *extra: str) -> TrainConfig:
    return load_train_config(None, [*TINY, f"out={str(out)!r}", *extra])


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "metrics.csv").open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


# ------------------------------------------------------------------------------------------ config


def test_config_file_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(
        "batch_size = 3\n[network]\nchannels = [16, 16, 32]\n"
        '[data]\nfov = "full"\n[loss]\nfocal_alpha = 0.25\n',
        encoding="utf-8",
    )
    config = load_train_config(
        path, ["optim.lr=0.01", "data.source=folder", "data.folder=/x", "loss.focal_alpha=none"]
    )
    assert config.batch_size == 3 and config.network.channels == (16, 16, 32)
    assert config.data.fov == "full" and config.data.source == "folder" and config.data.folder == "/x"
    assert config.optim.lr == 0.01 and isinstance(config.optim.lr, float)
    assert config.loss.focal_alpha is None
    assert config.network.components_per_class == TrainConfig().network.components_per_class
    # an inline table sets its keys, the file's others kept (it replaced the whole [data] table)
    table = load_train_config(path, ["data={seed=3, columns=128}"])
    assert (table.data.seed, table.data.columns, table.data.fov) == (3, 128, "full")
    assert table.data == load_train_config(path, ["data.seed=3", "data.columns=128"]).data


def test_the_per_class_defaults_follow_the_class_names():
    """They went by position: pedestrians first trained 3 components of a 4 m × 1.7 m prior, vehicles one
    of pedestrian size, and the export's mean widths followed (exit 0, no word)."""
    from model_export.export import default_postprocess

    config = load_train_config(None, ['network.class_names=["pedestrian", "vehicle", "bike"]'])
    net = config.network
    assert net.components_per_class == (1, 3, 1)
    assert net.size_priors == ((0.8, 0.66), (4.0, 1.7), (1.76, 0.6))
    assert default_postprocess(net).mean_widths == (0.66, 1.7, 0.6)
    # a subset (refused before: one per class), and what is given is kept as given
    assert load_train_config(
        None, ['network.class_names=["vehicle", "bike"]']
    ).network.components_per_class == (3, 1)
    given = load_train_config(
        None,
        ['network.class_names=["pedestrian", "vehicle", "bike"]', "network.components_per_class=[2, 2, 2]"],
    ).network
    assert given.components_per_class == (2, 2, 2) and given.size_priors == net.size_priors


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.learning_rate=1", "optim.learning_rate"),
        ("nosuch=1", "nosuch"),
        ("batch_size=two", "batch_size"),
        ("batch_size=2.5", "batch_size"),
        ("channels_last=1", "channels_last"),
        ("network.channels=[8, 8]", "network.channels"),
        ("data.fov=side", "data.fov"),
        ("data.vulnerable_draws=-1", "data.vulnerable_draws"),
        ("data.turns=1.5", "data.turns is a share of the frames"),
        ("data.turns=-0.1", "data.turns is a share"),
        ("data.columns=130", "data.columns must be divisible by 4"),
        # the image's bounds, at the config's reading (a traceback, or a sensor's "lasers" error once the
        # validation frames were simulated)
        ("data.rows=300", "data.rows must be in [2, 256] or unset, got 300"),
        ("data.columns=20000", "data.columns must be in [2, 16384] or unset, got 20000"),
        ("data.folder='/x'", 'data.folder is read with data.source = "folder" only'),
        ("optim=3", "optim"),
        ("batch_size", "key.sub=value"),
        ("dist_timeout_s=0", "dist_timeout_s must be a positive number of seconds"),
        ("dist_timeout_s=inf", "dist_timeout_s must be a finite number"),
        ("loss.log_sigma_weight=-5", "log_sigma_weight"),  # σ would run to its clamp
        # the runtime's mean-shift bounds (validation and the export run it): a traceback at the first
        # validation, after the run folder was written
        ("loss.iterations=500", "iterations must be an integer in [0, 100]"),
        ("loss.bin_size=0.0005", "bin_size must be a finite ≥ 0.001 m"),
        # classes are matched to labels by name: "car" trained as background, seen only by evaluate
        ('network.class_names=["car", "pedestrian", "bike"]', "no label maps to 'car'"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_train_config(None, [override])


def test_a_torchrun_rank_waits_in_collectives_as_long_as_dist_timeout_s(tmp_path, monkeypatch):
    """The process group gets the config's timeout (NCCL's own default, 10 minutes, is shorter than the
    barrier may wait for rank 0's first simulation of a large validation split)."""
    import torch.distributed as dist

    calls: list[dict] = []

    def init_process_group(**kwargs):
        calls.append(kwargs)
        raise RuntimeError("stop here: the group is all this test looks at")

    monkeypatch.setattr(dist, "init_process_group", init_process_group)
    for name, value in (("WORLD_SIZE", "2"), ("RANK", "1"), ("LOCAL_RANK", "1")):
        monkeypatch.setenv(name, value)
    config = load_train_config(None, ["dist_timeout_s=5400", f"out={str(tmp_path / 'run')!r}"])
    with pytest.raises(RuntimeError, match="stop here"):
        train(config, progress=False)
    assert calls == [{"backend": "gloo", "timeout": datetime.timedelta(minutes=90)}]


def test_vulnerable_draws_need_the_simulator():
    overrides = ["data.source='folder'", "data.folder='/x'", "data.vulnerable_draws=2"]
    with pytest.raises(ConfigError, match="needs source = simulator"):
        load_train_config(None, overrides)
    assert load_train_config(None, ["data.vulnerable_draws=2"]).data.vulnerable_draws == 2


def test_turns_need_the_simulators_front_view():
    for overrides in (["data.source='folder'", "data.folder='/x'"], ["data.fov='full'"]):
        with pytest.raises(ConfigError, match=r"data\.turns casts the simulator's scenes"):
            load_train_config(None, [*overrides, "data.turns=0.5"])
    assert load_train_config(None, ["data.turns=0.5"]).data.turns == 0.5
    assert load_train_config(None, []).data.turns == 0.0


def test_bad_config_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[network\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_train_config(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_train_config(tmp_path / "missing.toml")
    # an error is blamed on what made it: the file, or an override on a good file
    good, broken = tmp_path / "good.toml", tmp_path / "broken.toml"
    good.write_text("iterations = 5\n", encoding="utf-8")
    broken.write_text("iteratons = 5\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^--set: .*iteratons"):
        load_train_config(good, ["iteratons=3"])
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(broken))}: .*iteratons"):
        load_train_config(broken, ["batch_size=2"])


def test_config_toml_round_trip(tmp_path):
    config = load_train_config(
        None, [*TINY, "loss.focal_alpha=0.3", "data.sensor='/s.json'", "precision=bf16"]
    )
    path = tmp_path / "again.toml"
    path.write_text(config_to_toml(config), encoding="utf-8")
    assert load_train_config(path) == config


def test_parse_override_values():
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("x=true") == (["x"], True)
    assert parse_override("x=front") == (["x"], "front")
    assert parse_override("x = 'a=b'") == (["x"], "a=b")


def test_a_string_field_takes_an_unquoted_override_as_typed_where_toml_reads_a_number():
    # KITTI's drive folders are dates: TOML reads 2011_09_26 as the integer 20110926
    folder = ["data.source=folder", "data.folder=2011_09_26"]
    config = load_train_config(None, [*folder, "out=1e3", "init_weights_from=2026-01-01"])
    assert (config.data.folder, config.out, config.init_weights_from) == ("2011_09_26", "1e3", "2026-01-01")
    # quoted, a TOML string as ever; numbers for number fields; "none" still unsets an optional one
    config = load_train_config(None, [*folder, "out='0x10'", "batch_size=0x10", "init_weights_from=none"])
    assert config.out == "0x10" and config.batch_size == 16 and config.init_weights_from is None
    with pytest.raises(ConfigError, match=r"batch_size must be an integer, got 'x'"):
        load_train_config(None, ["batch_size=x"])
    with pytest.raises(ConfigError, match=r"network is a table \(\[network\]\), got 5"):
        load_train_config(None, ["network=5"])


def test_shipped_configs_load():
    root = Path(__file__).resolve().parents[2] / "configs"
    paper = load_train_config(root / "paper.toml")
    assert paper.optim.lr == 0.002 and paper.optim.decay == 0.99 and paper.optim.decay_every == 150
    assert paper.network.channels == (64, 64, 128)
    assert paper.loss.corner_symmetry == (1, 4, 2)  # vehicle, pedestrian, bike
    # runs choose checkpoints on sim-dev; sim-val is the model card's
    assert paper.validation.split == "sim-dev"
    assert load_train_config(root / "shipped-cpu.toml").validation.split == "sim-dev"
    # and on both orientations (BENCHMARKS.md "Mirror symmetry")
    assert paper.validation.mirror and load_train_config(root / "shipped-cpu.toml").validation.mirror
    smoke = load_train_config(root / "smoke.toml")
    assert smoke.data.source == "simulator"


# ------------------------------------------------------------------------------------------ the loop


def test_train_writes_metrics_checkpoints_and_lr_schedule(tmp_path):
    out = tmp_path / "run"
    config = _tiny(out, "iterations=5", "checkpoint_every=2", "optim.decay=0.5", "optim.decay_every=2")
    result = train(config, progress=False)
    assert result.step == 5 and math.isfinite(result.last_losses["total"])
    rows = [r for r in _rows(out) if r["phase"] == "train"]
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5]
    for row in rows:
        # the lr a step ran with: 0.002 · 0.5^⌊(step − 1) / 2⌋ (StepLR after every step)
        assert float(row["lr"]) == pytest.approx(0.002 * 0.5 ** ((int(row["step"]) - 1) // 2))
        parts = {k: float(row[k]) for k in ("total", "classification", "regression")}
        assert parts["total"] == pytest.approx(parts["classification"] + parts["regression"], rel=1e-6)
    assert {p.name for p in out.glob("*.pt")} == {"last.pt", "step_2.pt", "step_4.pt"}
    model, state = load_checkpoint(out / "last.pt")
    assert state.step == 5 and parameter_digest(model) == parameter_digest(result.model)
    assert load_train_config(out / "config.toml") == config


def test_without_step_checkpoints_last_pt_is_still_written_every_checkpoint_every(tmp_path, monkeypatch):
    """A run whose files are counted (the leased GPU) keeps last.pt alone, rewritten as often as the
    step checkpoints would be, so a killed run loses at most checkpoint_every steps."""
    import model_export.train as train_module

    written: list[tuple[str, int]] = []
    save = train_module._checkpoint

    def recording(path, model, optimizer, scheduler, step, *rest):
        written.append((path.name, step))
        save(path, model, optimizer, scheduler, step, *rest)

    monkeypatch.setattr(train_module, "_checkpoint", recording)
    out = tmp_path / "run"
    train(_tiny(out, "iterations=5", "checkpoint_every=2", "step_checkpoints=false"), progress=False)
    assert written == [("last.pt", 2), ("last.pt", 4), ("last.pt", 5)]
    assert {p.name for p in out.glob("*.pt")} == {"last.pt"}


def test_resume_continues_exactly(tmp_path):
    # a decay after step 3: a resumed scheduler that restarted its count would miss it
    schedule = ("optim.decay=0.5", "optim.decay_every=3")
    straight = train(_tiny(tmp_path / "a", "iterations=4", *schedule), progress=False)
    train(_tiny(tmp_path / "b", "iterations=2", *schedule), progress=False)
    resumed = train(_tiny(tmp_path / "b", "iterations=4", *schedule), resume=True, progress=False)
    assert resumed.step == 4
    assert parameter_digest(resumed.model) == parameter_digest(straight.model)
    for name, buffer in straight.model.state_dict().items():
        assert torch.equal(buffer, resumed.model.state_dict()[name]), name
    a, b = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert [r["step"] for r in a] == [r["step"] for r in b]
    assert [(r["total"], r["lr"]) for r in a] == [(r["total"], r["lr"]) for r in b]
    # each row names its process's session, so the learning curve adds the sessions' times up
    assert len({r["session"] for r in a}) == 1 and len({r["session"] for r in b}) == 2


def test_a_sensor_whose_front_image_the_network_cannot_take_is_refused_before_the_first_step(tmp_path):
    # columns_360 = 2056 is a multiple of 4, its front quarter (514 columns) is not: the network halves the
    # width twice, and the run failed at its first step with a shape error
    sensor = tmp_path / "sensor.json"
    dataclasses.replace(default_sensor_model(), columns_360=2056).save(sensor)
    odd = ("iterations=1", f"data.sensor={str(sensor)!r}", "data.columns=none", "data.rows=none")
    with pytest.raises(TrainError, match=r"514 columns wide \(a quarter of data.sensor's columns_360=2056"):
        train(_tiny(tmp_path / "odd", *odd), progress=False)
    assert not (tmp_path / "odd").exists() or not any((tmp_path / "odd").iterdir())


def test_a_shift_as_wide_as_the_front_image_is_refused(tmp_path):
    # the shift clears the columns it brings in: at the width, every image was blank and the loss 0
    with pytest.raises(TrainError, match=r"augment.max_shift=64 is not less than the image's width \(64"):
        train(_tiny(tmp_path / "wide", "iterations=1", "augment.max_shift=64"), progress=False)
    assert not (tmp_path / "wide" / "last.pt").exists()
    train(_tiny(tmp_path / "ok", "iterations=1", "augment.max_shift=63"), progress=False)


def test_a_resumed_run_drops_tensorboard_points_past_its_checkpoint(tmp_path, monkeypatch):
    # The CSV drops the rows an interrupted run logged after its last checkpoint; TensorBoard keeps its
    # events unless told the step to purge from, and showed both values of those steps.
    import sys
    import types

    opened: list[dict] = []

    class RecordingWriter:
        def __init__(self, log_dir: str, **kwargs: object) -> None:
            opened.append({"log_dir": log_dir, **kwargs})

        def add_scalar(self, *args: object, **kwargs: object) -> None:
            pass

        def flush(self) -> None:
            pass

        def close(self) -> None:
            pass

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = RecordingWriter  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    train(_tiny(tmp_path / "r", "iterations=2"), progress=False)
    train(_tiny(tmp_path / "r", "iterations=3"), resume=True, progress=False)
    assert [o.get("purge_step") for o in opened] == [None, 3]


def test_resume_refusals(tmp_path):
    with pytest.raises(TrainError, match="not found"):
        train(_tiny(tmp_path / "none", "iterations=1"), resume=True, progress=False)
    train(_tiny(tmp_path / "r", "iterations=1"), progress=False)
    with pytest.raises(TrainError, match="already holds a run"):
        train(_tiny(tmp_path / "r", "iterations=2"), progress=False)
    (tmp_path / "a-file").write_text("kept")
    with pytest.raises(TrainError, match="a-file is a file: --out names the run's folder"):
        train(_tiny(tmp_path / "a-file", "iterations=1"), progress=False)
    with pytest.raises(TrainError, match="optim"):
        train(_tiny(tmp_path / "r", "iterations=2", "optim.lr=0.1"), resume=True, progress=False)
    # a last.pt cut short (a disk that filled): one line naming it, with and without the run's config.toml
    last = tmp_path / "r" / "last.pt"
    last.write_bytes(last.read_bytes()[:20000])
    with pytest.raises(TrainError, match=r"--resume: cannot load .*last.pt: .* is not a LaserNet checkpoint"):
        train(_tiny(tmp_path / "r", "iterations=2"), resume=True, progress=False)
    (tmp_path / "r" / "config.toml").unlink()
    with pytest.raises(TrainError, match=r"--resume: cannot load .*last.pt: .* is not a LaserNet checkpoint"):
        run_cli(None, [], out=str(tmp_path / "r"), resume=True, progress=False)


@pytest.fixture(scope="module")
def trunk(tmp_path_factory) -> tuple[LaserNet, str]:
    """A tiny trained run's model and the ``init_trunk_from`` override that points at it."""
    out = tmp_path_factory.mktemp("trunk")
    model = train(_tiny(out, "iterations=3"), progress=False).model
    return model, f"init_trunk_from={str(out / 'last.pt')!r}"


def test_init_trunk_from_copies_the_trunk_and_starts_a_fresh_head(tmp_path, trunk):
    source, init = trunk
    # another head (unimodal, mean-only) on the same trunk: the training-side ablation's set-up
    variant = (
        init,
        "network.components_per_class=[1, 1, 1]",
        "network.predict_sigma=false",
        "seed=5",
    )
    started = train(_tiny(tmp_path / "dst", "iterations=0", *variant), progress=False).model
    torch.manual_seed(5)
    fresh = LaserNet(started.config)
    for name, value in started.state_dict().items():
        expected = (fresh if name.startswith("head.") else source).state_dict()[name]
        assert torch.equal(value, expected), name
    assert not torch.equal(started.head.bias, source.head.bias[: started.head.bias.numel()])
    # a run started so trains and resumes as any other
    trained = train(_tiny(tmp_path / "dst2", "iterations=2", *variant), progress=False)
    assert trained.step == 2 and parameter_digest(trained.model) != parameter_digest(started)
    resumed = train(_tiny(tmp_path / "dst2", "iterations=3", *variant), resume=True, progress=False)
    assert resumed.step == 3


def test_freeze_trunk_trains_the_prediction_layer_alone(tmp_path, monkeypatch, trunk):
    source, init = trunk
    frozen = (
        init,
        "freeze_trunk=true",
        "network.components_per_class=[1, 1, 1]",
        "validation.every=2",
        "validation.frames=1",
    )
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    result = train(_tiny(tmp_path / "dst", "iterations=4", *frozen), progress=False)
    trained, before = result.model.state_dict(), source.state_dict()
    for name, value in trained.items():
        if not name.startswith("head."):
            # weights and batch-norm running statistics alike, through a validation in between
            assert torch.equal(value, before[name]), name
    torch.manual_seed(0)
    assert not torch.equal(trained["head.weight"], LaserNet(result.model.config).head.weight)
    resumed = train(_tiny(tmp_path / "dst", "iterations=5", *frozen), resume=True, progress=False)
    assert resumed.step == 5
    with pytest.raises(TrainError, match="freeze_trunk"):
        train(_tiny(tmp_path / "dst", "iterations=6", *frozen[:1], *frozen[2:]), resume=True, progress=False)
    with pytest.raises(ConfigError, match="needs init_trunk_from or init_weights_from"):
        _tiny(tmp_path / "x", "freeze_trunk=true")


def test_init_trunk_from_refuses_another_trunk(tmp_path, trunk):
    # each side's value named as its own
    channels = trunk[0].config.channels
    theirs = re.escape(f"the checkpoint's channels={channels}; this run's channels=(8, 8, 16)")
    with pytest.raises(TrainError, match=rf"network channels differ from this run's \({theirs}\)"):
        train(_tiny(tmp_path / "a", "iterations=1", trunk[1], "network.channels=[8, 8, 16]"), progress=False)
    with pytest.raises(TrainError, match="cannot load"):
        train(_tiny(tmp_path / "b", "iterations=1", "init_trunk_from='/nonexistent.pt'"), progress=False)


def test_init_weights_from_starts_a_fine_tune_from_every_weight(tmp_path, trunk):
    source, init = trunk
    init = init.replace("init_trunk_from", "init_weights_from")
    # a fine-tune with another loss and learning rate: the weights carry over, the optimizer starts anew
    tune = (init, "loss.corner_symmetry=[1, 4, 2]", "optim.lr=0.0005")
    started = train(_tiny(tmp_path / "ft0", "iterations=0", *tune), progress=False).model
    for name, value in started.state_dict().items():
        assert torch.equal(value, source.state_dict()[name]), name
    tuned = train(_tiny(tmp_path / "ft", "iterations=2", *tune), progress=False)
    assert tuned.step == 2 and parameter_digest(tuned.model) != parameter_digest(source)
    assert [float(r["lr"]) for r in _rows(tmp_path / "ft") if r["phase"] == "train"] == [0.0005, 0.0005]
    assert train(_tiny(tmp_path / "ft", "iterations=3", *tune), resume=True, progress=False).step == 3
    # the head too must fit: another K is refused, with the field named
    with pytest.raises(TrainError, match="components_per_class"):
        train(
            _tiny(tmp_path / "k", "iterations=1", init, "network.components_per_class=[1, 1, 1]"),
            progress=False,
        )
    with pytest.raises(ConfigError, match="exclude each other"):
        _tiny(tmp_path / "both", init, trunk[1])
    # a frozen trunk under the checkpoint's own head (the corner-symmetry probe)
    frozen = train(_tiny(tmp_path / "fz", "iterations=2", init, "freeze_trunk=true"), progress=False).model
    for name, value in frozen.state_dict().items():
        if not name.startswith("head."):
            assert torch.equal(value, source.state_dict()[name]), name


def test_class_weights_need_the_background_and_one_entry_per_class(tmp_path):
    with pytest.raises(ConfigError, match="background's weight, then one per class"):
        _tiny(tmp_path / "w", "loss.class_weights=[1, 5, 13]")
    with pytest.raises(ConfigError, match="exclude each other"):
        _tiny(tmp_path / "w", "loss.class_weights=[1, 1, 5, 13]", "loss.focal_alpha=0.25")


def test_corner_symmetry_needs_one_entry_per_class(tmp_path):
    with pytest.raises(ConfigError, match="one entry per class"):
        _tiny(tmp_path / "s", "loss.corner_symmetry=[1, 4]")
    with pytest.raises(ConfigError, match="1, 2 or 4"):
        _tiny(tmp_path / "s", "loss.corner_symmetry=[1, 3, 1]")


def test_mirror_consistency_needs_paired_flips_and_pairs_need_an_even_batch(tmp_path):
    with pytest.raises(ConfigError, match=r"needs augment\.paired_flip"):
        _tiny(tmp_path / "m", "loss.mirror_consistency=1.0")
    with pytest.raises(ConfigError, match="batch_size must be even"):
        _tiny(tmp_path / "m", "augment.paired_flip=true", "batch_size=3")
    with pytest.raises(ConfigError, match="mirror_consistency"):
        _tiny(tmp_path / "m", "augment.paired_flip=true", "loss.mirror_consistency=-1")


def test_paired_runs_log_the_mirror_consistency_and_others_leave_it_blank(tmp_path):
    """The consistency column is L_mirror of the step's pairs, measured whether or not it is trained;
    a run without pairs did not measure it and leaves the column empty (not a 0 that reads as
    perfectly symmetric). Trained with a weight, it is part of the total."""
    plain = tmp_path / "plain"
    train(_tiny(plain, "iterations=2", "log_every=1"), progress=False)
    assert [row["consistency"] for row in _rows(plain)] == ["", ""]
    measured = tmp_path / "measured"
    train(_tiny(measured, "iterations=2", "log_every=1", "augment.paired_flip=true"), progress=False)
    rows = _rows(measured)
    assert all(float(row["consistency"]) > 0 for row in rows)
    for row in rows:  # not trained: the total is the paper's loss
        assert float(row["total"]) == pytest.approx(float(row["classification"]) + float(row["regression"]))
    trained = tmp_path / "trained"
    config = _tiny(
        trained, "iterations=1", "log_every=1", "augment.paired_flip=true", "loss.mirror_consistency=2.0"
    )
    train(config, progress=False)
    (row,) = _rows(trained)
    parts = float(row["classification"]) + float(row["regression"]) + 2.0 * float(row["consistency"])
    assert float(row["total"]) == pytest.approx(parts)


def test_resume_of_a_checkpoint_from_before_a_config_key(tmp_path):
    out = tmp_path / "old"
    train(_tiny(out, "iterations=1"), progress=False)
    payload = torch.load(out / "last.pt", weights_only=True)
    del payload["extra"]["train_config"]["freeze_trunk"]  # as written before the key existed
    torch.save(payload, out / "last.pt")
    assert train(_tiny(out, "iterations=2"), resume=True, progress=False).step == 2


def test_a_resume_across_a_simulator_version_warns_and_continues(tmp_path, capsys):
    from model_export.data.simulator import SIMULATOR_VERSION

    out = tmp_path / "sim"
    train(_tiny(out, "iterations=1"), progress=False)
    assert torch.load(out / "last.pt", weights_only=True)["extra"]["simulator_version"] == SIMULATOR_VERSION
    train(_tiny(out, "iterations=2"), resume=True, progress=False)
    assert "simulator version" not in capsys.readouterr().err
    payload = torch.load(out / "last.pt", weights_only=True)
    del payload["extra"]["simulator_version"]  # as written before the key existed: version 1
    torch.save(payload, out / "last.pt")
    assert train(_tiny(out, "iterations=3"), resume=True, progress=False).step == 3
    assert (
        f"trained on simulator version 1; it resumes on version {SIMULATOR_VERSION}"
        in capsys.readouterr().err
    )


def test_a_resume_on_other_object_statistics_warns(tmp_path, monkeypatch, capsys):
    """The simulator's statistics come from $LASERNET_KITTI_STATS, not the config: a resume without it
    went on silently on the built-in ones. The same file under another path is the same statistics."""
    stats = Path(os.environ["LASERNET_KITTI_STATS"]) if os.environ.get("LASERNET_KITTI_STATS") else None
    if stats is None:
        pytest.skip("needs the KITTI label statistics: set LASERNET_KITTI_STATS")
    copy = tmp_path / "elsewhere.csv"
    shutil.copyfile(stats, copy)
    out = tmp_path / "stats"
    train(_tiny(out, "iterations=1"), progress=False)
    monkeypatch.setenv("LASERNET_KITTI_STATS", str(copy))  # the device's copy: no warning
    train(_tiny(out, "iterations=2"), resume=True, progress=False)
    assert "object statistics" not in capsys.readouterr().err
    monkeypatch.delenv("LASERNET_KITTI_STATS")
    assert train(_tiny(out, "iterations=3"), resume=True, progress=False).step == 3
    err = capsys.readouterr().err
    assert "warning: this run trained on the object statistics sha256:" in err
    assert "it resumes on builtin ($LASERNET_KITTI_STATS), whose scenes differ" in err


def test_validation_rows_and_bf16_channels_last(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "v"
    config = _tiny(
        out,
        "iterations=2",
        "validation.every=1",
        "validation.frames=2",
        "precision=bf16",
        "channels_last=true",
    )
    result = train(config, progress=False)
    assert math.isfinite(result.last_losses["total"])
    val = [r for r in _rows(out) if r["phase"] == "val"]
    assert [r["step"] for r in val] == ["1", "2"]
    for row in val:
        for name in ("vehicle", "pedestrian", "bike"):
            value = float(row[f"ap40_{name}"])
            assert math.isnan(value) or 0.0 <= value <= 1.0
    assert (tmp_path / "cache").is_dir()
    # without the progress bar (--no-progress) each validation still prints its line, as README says
    shown = [line for line in capsys.readouterr().out.splitlines() if line.startswith("validation at step")]
    assert len(shown) == 2


def test_it_per_s_counts_the_training_steps_alone(tmp_path, monkeypatch):
    """A row's rate leaves out the checkpoint and the validation since the row before (a row after a
    validation of 200 frames said 1.7 it/s, its steps ran at 7): here each checkpoint takes 0.5 s more."""
    real = train_module._checkpoint

    def slow_checkpoint(*args, **kwargs):
        time.sleep(0.5)
        return real(*args, **kwargs)

    monkeypatch.setattr(train_module, "_checkpoint", slow_checkpoint)
    out = tmp_path / "rate"
    train(_tiny(out, "iterations=3", "log_every=1", "checkpoint_every=1"), progress=False)
    rows = [r for r in _rows(out) if r["phase"] == "train"]
    assert len(rows) == 3
    for row in rows:
        step_s = float(row["data_s"]) + float(row["compute_s"])
        assert 1 / float(row["it_per_s"]) < step_s + 0.25, row
    # nor the validation a resumed run owes its checkpoint's step before its first new one
    monkeypatch.setattr(train_module, "_checkpoint", real)
    real_validate = train_module.validate

    def slow_validate(*args, **kwargs):
        time.sleep(0.5)
        return real_validate(*args, **kwargs)

    monkeypatch.setattr(train_module, "validate", slow_validate)
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    resumed = ("iterations=4", "log_every=1", "validation.every=3", "validation.frames=1")
    train(_tiny(out, *resumed), resume=True, progress=False)
    rows = _rows(out)
    assert [r["phase"] for r in rows if int(r["step"]) == 3] == ["train", "val"]  # validated at 3, then 4
    row = next(r for r in rows if r["step"] == "4" and r["phase"] == "train")
    assert 1 / float(row["it_per_s"]) < float(row["data_s"]) + float(row["compute_s"]) + 0.25, row


def test_progress_prints_each_validation_as_the_csv_row_records_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "shown"
    common = ("iterations=2", "validation.every=1", "validation.frames=2", "validation.split='sim-dev'")
    train(_tiny(out, *common, "validation.mirror=true"), progress=True)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("validation at")]
    rows = [r for r in _rows(out) if r["phase"] == "val"]
    assert len(lines) == len(rows) == 2
    for line, row in zip(lines, rows, strict=True):
        head = f"validation at step {row['step']}, {row['val_split']} (2 frames, "
        assert line.startswith(head), line
        for suffix in ("", "_mirrored"):
            cells = []
            for name in ("vehicle", "pedestrian", "bike"):
                value = float(row[f"ap40_{name}{suffix}"])
                cells.append(f"{name} {'—' if math.isnan(value) else f'{100 * value:.1f}'}")
            assert ", ".join(cells) in line, (suffix, line)
        assert "; mirrored vehicle " in line and "sides" not in line


def test_validation_on_sim_dev_leaves_sim_val_unmade(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "dev"
    train(
        _tiny(out, "iterations=1", "validation.every=1", "validation.frames=1", "validation.split='sim-dev'"),
        progress=False,
    )
    assert [r["phase"] for r in _rows(out)] == ["train", "val"]
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["sim-dev-v2-n1"]
    with pytest.raises(ConfigError, match=r"validation\.split must be one of sim-val, sim-dev"):
        _tiny(out, "validation.split='train'")


def test_mirror_or_sides_without_validation_warns_that_they_score_nothing(tmp_path, monkeypatch, capsys):
    """A config that validates mirrored and side views, run with validation turned off by a flag, says the
    two are unused rather than leaving the user to find no columns in metrics.csv."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    train(
        _tiny(tmp_path / "off", "iterations=1", "validation.mirror=true", "validation.sides=true"),
        progress=False,
    )
    err = capsys.readouterr().err
    assert "validation.every is 0, so validation.mirror and validation.sides score nothing" in err
    assert [r["phase"] for r in _rows(tmp_path / "off")] == ["train"]
    train(_tiny(tmp_path / "mirror", "iterations=1", "validation.mirror=true"), progress=False)
    assert "validation.every is 0, so validation.mirror scores nothing" in capsys.readouterr().err
    train(_tiny(tmp_path / "plain", "iterations=1"), progress=False)
    assert "validation.every is 0" not in capsys.readouterr().err


def test_validation_rows_record_their_split_and_a_resume_onto_another_warns(tmp_path, monkeypatch, capsys):
    from model_export.data.simulator import SIM_DEV, SIM_VAL

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "switch"
    common = ("validation.every=1", "validation.frames=1")
    train(_tiny(out, "iterations=1", *common, "validation.split='sim-dev'"), progress=False)
    train(_tiny(out, "iterations=2", *common, "validation.split='sim-dev'"), resume=True, progress=False)
    assert "validation rows" not in capsys.readouterr().err  # the same frames: nothing to say
    train(_tiny(out, "iterations=3", *common, "validation.split='sim-val'"), resume=True, progress=False)
    assert (
        f"measured on {SIM_DEV.folder_name}, 1 frames; from here on they are measured on "
        f"{SIM_VAL.folder_name}, 1 frames" in capsys.readouterr().err
    )
    val = [(r["step"], r["val_split"], r["val_frames"]) for r in _rows(out) if r["phase"] == "val"]
    assert val == [
        ("1", SIM_DEV.folder_name, "1"),
        ("2", SIM_DEV.folder_name, "1"),
        ("3", SIM_VAL.folder_name, "1"),
    ]
    assert all(r["val_split"] == r["val_frames"] == "" for r in _rows(out) if r["phase"] == "train")

    # a metrics.csv from before the columns: its rows are kept, and the resume says it cannot compare
    rows = _rows(out)
    with (out / "metrics.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, [k for k in rows[0] if k not in ("val_split", "val_frames")])
        writer.writeheader()
        writer.writerows({k: v for k, v in r.items() if k not in ("val_split", "val_frames")} for r in rows)
    train(_tiny(out, "iterations=4", *common, "validation.split='sim-val'"), resume=True, progress=False)
    assert "measured on frames it did not record" in capsys.readouterr().err
    assert [r["val_split"] for r in _rows(out) if r["phase"] == "val"] == ["", "", "", SIM_VAL.folder_name]


def test_validation_and_export_run_the_post_processing_the_loss_trained_for(tmp_path, monkeypatch):
    """A run without mean shift in its loss (per-pixel σ), or without σ (mean-only), is validated and
    exported as it was trained (paper Table 3's settings), not with mean shift on and the likelihood
    score: fused at inference, per-pixel σ shrinks √n-fold, and without σ the likelihood is √n/2."""
    from model_export.export import export_onnx
    from service.model_metadata import ModelMetadata

    seen = []
    real = train_module.postprocess
    monkeypatch.setattr(train_module, "postprocess", lambda *a: seen.append(a[-1]) or real(*a))
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = ("iterations=1", "validation.every=1", "validation.frames=1", "validation.split='sim-dev'")
    changes = (
        "loss.mean_shift=false",
        "loss.bin_size=0.25",
        "loss.iterations=2",
        "network.predict_sigma=false",
    )
    train(_tiny(tmp_path / "r", *common, *changes), progress=False)
    assert seen and all(
        (c.mean_shift, c.bin_size, c.iterations, c.mean_only, c.nms) == (False, 0.25, 2, True, NmsMode.FIXED)
        for c in seen
    )
    export_onnx(tmp_path / "r" / "last.pt", tmp_path / "r.onnx")
    import onnx

    props = {p.key: p.value for p in onnx.load(str(tmp_path / "r.onnx")).metadata_props}
    exported = ModelMetadata.from_props(props).postprocess
    assert (exported.mean_shift, exported.bin_size, exported.mean_only, exported.nms) == (
        False,
        0.25,
        True,
        NmsMode.FIXED,
    )
    assert exported.score_formula == "probability"


def test_validation_mirror_adds_the_mirrored_ap_columns_to_the_validation_rows(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = ("iterations=1", "validation.every=1", "validation.frames=1", "validation.split='sim-dev'")
    train(_tiny(tmp_path / "m", *common, "validation.mirror=true"), progress=False)
    train(_tiny(tmp_path / "plain", *common), progress=False)
    names = ("vehicle", "pedestrian", "bike")
    mirrored = {r["phase"]: [r[f"ap40_{n}_mirrored"] for n in names] for r in _rows(tmp_path / "m")}
    assert mirrored["train"] == ["", "", ""]
    assert all(math.isnan(float(v)) or 0.0 <= float(v) <= 1.0 for v in mirrored["val"])
    plain = [r for r in _rows(tmp_path / "plain") if r["phase"] == "val"]
    assert [plain[0][f"ap40_{n}_mirrored"] for n in names] == ["", "", ""]


def test_mirrored_validation_scores_the_flipped_images_against_the_same_objects(tmp_path, monkeypatch):
    """The shipped checkpoint finds sim-dev's vehicles about as well on the flipped images as on the images:
    only if its outputs are flipped back (boxes left at -y match nothing at +y)."""
    from model_export.dataset import image_spec
    from model_export.train import load_validation_set, validate
    from model_export.train_config import DataConfig

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    shipped = Path(__file__).resolve().parents[2] / "models" / "shipped-cpu" / "checkpoint.pt"
    model, _ = load_checkpoint(shipped)
    data = load_validation_set(image_spec(DataConfig(), model.config.class_names), 4, "sim-dev")
    ap = validate(model, data).get("vehicle").ap40
    ap_mirrored = validate(model, data, mirrored=True).get("vehicle").ap40
    assert ap > 0.3 and ap_mirrored > 0.5 * ap, (ap, ap_mirrored)


def test_validation_sides_adds_the_side_quarters_ap_columns_to_the_validation_rows(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = ("iterations=1", "validation.every=1", "validation.frames=1", "validation.split='sim-dev'")
    train(_tiny(tmp_path / "s", *common, "validation.sides=true"), progress=False)
    names = ("vehicle", "pedestrian", "bike")
    sides = {r["phase"]: [r[f"ap40_{n}_sides"] for n in names] for r in _rows(tmp_path / "s")}
    assert sides["train"] == ["", "", ""]
    assert all(math.isnan(float(v)) or 0.0 <= float(v) <= 1.0 for v in sides["val"])
    assert all(r[f"ap40_{n}_mirrored"] == "" for r in _rows(tmp_path / "s") for n in names)
    with pytest.raises(ConfigError, match=r'validation\.sides .* needs data\.fov = "front"'):
        _tiny(tmp_path / "f", "validation.sides=true", "data.fov='full'")


def test_validation_shards_split_the_frames_among_ranks(tmp_path, monkeypatch):
    """A distributed run's ranks each load a share: frames rank, rank + world, …, each image with its
    place in the whole set (a frame's three side quarters together), which the shares make up exactly."""
    import numpy as np

    from model_export.dataset import image_spec
    from model_export.train import ValidationSet, load_side_validation_set, load_validation_set
    from model_export.train_config import DataConfig

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    spec = image_spec(DataConfig(columns=64, rows=16), ("vehicle", "pedestrian", "bike"))
    for load, frames, per_frame in ((load_validation_set, 5, 1), (load_side_validation_set, 3, 3)):
        whole = load(spec, frames, "sim-dev")
        shares = [load(spec, frames, "sim-dev", shard=(rank, 2)) for rank in range(2)]
        assert whole.positions == tuple(range(frames * per_frame)) and whole.size == frames * per_frame
        assert [s.size for s in shares] == [whole.size] * 2
        frames_of = [sorted({p // per_frame for p in s.positions}) for s in shares]
        assert frames_of == [list(range(0, frames, 2)), list(range(1, frames, 2))]
        assert sorted(p for s in shares for p in s.positions) == list(whole.positions)
        for share in shares:
            for position, image, gt in zip(share.positions, share.images, share.ground_truth, strict=True):
                assert np.array_equal(image, whole.images[position])
                assert np.array_equal(gt.corners, whole.ground_truth[position].corners)
        # more ranks than frames: a rank may hold none
        assert load(spec, frames, "sim-dev", shard=(frames, frames + 1)).images == ()
        with pytest.raises(ValueError, match="0 <= rank < world size"):
            load(spec, frames, "sim-dev", shard=(2, 2))
    with pytest.raises(ValueError, match="2 images but 1 positions"):
        ValidationSet(whole.images[:2], whole.ground_truth[:2], "x", positions=(0,))
    with pytest.raises(ValueError, match="2 images but 1 ground truths"):
        ValidationSet(whole.images[:2], whole.ground_truth[:1], "x")


def test_a_rank_s_share_of_the_validation_frames_warns_of_no_change(capsys):
    """A distributed resume names the whole set, as its rows do (val_frames), not rank 0's share."""
    from types import SimpleNamespace

    from model_export.evaluation import GroundTruth
    from model_export.train import ValidationSet, _warn_validation_change

    share = ValidationSet((np.zeros(1),) * 2, (GroundTruth.empty(),) * 2, "sim-dev-v2", (0, 2), 4)
    _warn_validation_change(SimpleNamespace(last_validation="sim-dev-v2, 4 frames"), share)
    assert capsys.readouterr().err == ""
    _warn_validation_change(SimpleNamespace(last_validation="sim-dev-v2, 8 frames"), share)
    assert "measured on sim-dev-v2, 8 frames; from here on they are measured on sim-dev-v2, 4 frames" in (
        capsys.readouterr().err
    )


def test_side_validation_scores_each_quarter_turned_to_face_forward(tmp_path, monkeypatch):
    """The shipped checkpoint finds sim-dev's vehicles in the side quarters (surround's left, back and right
    AP@40 are 22–49 % on 200 frames): only if the points and the boxes are turned alike, each quarter to the
    front; a quarter left where it is lies outside the front view and scores nothing."""
    from model_export.dataset import image_spec
    from model_export.train import load_side_validation_set, validate
    from model_export.train_config import DataConfig

    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    shipped = Path(__file__).resolve().parents[2] / "models" / "shipped-cpu" / "checkpoint.pt"
    model, _ = load_checkpoint(shipped)
    spec = image_spec(DataConfig(), model.config.class_names)
    data = load_side_validation_set(spec, 3, "sim-dev")
    assert len(data.images) == len(data.ground_truth) == 9 and data.name.endswith("-sides")
    assert validate(model, data).get("vehicle").ap40 > 0.15
    # the same images against their quarters' boxes left unturned: the front region holds other objects
    unturned = tuple(gt.turned(1 + index % 3) for index, gt in enumerate(data.ground_truth))
    wrong = dataclasses.replace(data, ground_truth=unturned)
    assert validate(model, wrong).get("vehicle").ap40 < 0.05
    with pytest.raises(ValueError, match="turned to face a front view"):
        load_side_validation_set(image_spec(DataConfig(fov="full"), model.config.class_names), 1, "sim-dev")


def test_the_validation_splits_are_the_simulators():
    from model_export.data.simulator import EVAL_SPLITS
    from model_export.train_config import VALIDATION_SPLITS

    assert VALIDATION_SPLITS == tuple(split.name for split in EVAL_SPLITS)


@pytest.mark.parametrize("native", [False, True])
def test_bf16_on_a_cpu_without_bf16_kernels_warns(tmp_path, monkeypatch, capsys, native):
    monkeypatch.setattr(train_module, "bf16_is_native", lambda device: native)
    train(_tiny(tmp_path / "w", "iterations=1", "precision=bf16"), progress=False)
    warned = "warning: precision=bf16" in capsys.readouterr().err
    assert warned is not native


def test_fp32_never_asks_about_bf16(tmp_path, monkeypatch, capsys):
    def ask(device):
        raise AssertionError("fp32 training asked for bf16 support")

    monkeypatch.setattr(train_module, "bf16_is_native", ask)
    train(_tiny(tmp_path / "f", "iterations=1", "precision=fp32"), progress=False)
    assert "warning" not in capsys.readouterr().err


def test_a_time_limit_ends_the_run_as_a_last_step_that_resume_continues(tmp_path, monkeypatch):
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = ("checkpoint_every=100", "validation.every=100", "validation.frames=2", "optim.decay_every=2")
    out = tmp_path / "t"
    config = _tiny(out, "iterations=50", *common)
    # Any first step ends past a nanosecond: the run stops after it, checkpointed and validated.
    stopped = train(config, progress=False, time_limit_s=1e-9)
    assert stopped.step == 1 and math.isfinite(stopped.last_losses["total"])
    assert load_checkpoint(out / "last.pt")[1].step == 1
    assert [(r["step"], r["phase"]) for r in _rows(out)] == [("1", "train"), ("1", "val")]
    resumed = train(dataclasses.replace(config, iterations=3), resume=True, progress=False)
    straight = train(_tiny(tmp_path / "s", "iterations=3", *common), progress=False)
    assert resumed.step == 3 and parameter_digest(resumed.model) == parameter_digest(straight.model)
    # A generous limit changes nothing.
    assert train(_tiny(tmp_path / "g", "iterations=2"), progress=False, time_limit_s=3600).step == 2
    for bad in (0, -1.0, math.nan):
        with pytest.raises(TrainError, match="time limit"):
            train(_tiny(tmp_path / "z", "iterations=1"), progress=False, time_limit_s=bad)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_ends_the_run_after_its_step_checkpointed_for_resume(tmp_path, monkeypatch, signum):
    """The signal comes during step 2: that step finishes, last.pt holds it (no validation), the handlers
    are back as they were, and resume goes on exactly as a run that was never stopped."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    calls = []
    real = train_module._float_outputs

    def signalling(raw):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signum)  # delivered now, in this (the main) thread
        return real(raw)

    monkeypatch.setattr(train_module, "_float_outputs", signalling)
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = ("checkpoint_every=100", "validation.every=100", "validation.frames=2", "optim.decay_every=2")
    out = tmp_path / "i"
    config = _tiny(out, "iterations=50", *common)
    stopped = train(config, progress=False)
    assert stopped.step == 2 and stopped.stopped == signal.Signals(signum).name
    assert load_checkpoint(out / "last.pt")[1].step == 2
    assert [(r["step"], r["phase"]) for r in _rows(out)] == [("1", "train"), ("2", "train")]
    assert {s: signal.getsignal(s) for s in before} == before
    monkeypatch.setattr(train_module, "_float_outputs", real)
    resumed = train(dataclasses.replace(config, iterations=4), resume=True, progress=False)
    straight = train(_tiny(tmp_path / "s", "iterations=4", *common), progress=False)
    assert resumed.step == 4 and resumed.stopped is None
    assert parameter_digest(resumed.model) == parameter_digest(straight.model)


def test_a_run_stopped_at_a_validation_step_validates_it_when_resumed(tmp_path, monkeypatch):
    """The signal comes during step 2, a validation step: the run checkpoints and stops without
    validating, and the resumed run measures step 2's row first, the row a run never stopped writes."""
    calls = []
    real = train_module._float_outputs

    def signalling(raw):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signal.SIGTERM)
        return real(raw)

    monkeypatch.setattr(train_module, "_float_outputs", signalling)
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    common = (
        "checkpoint_every=100",
        "validation.every=2",
        "validation.frames=2",
        "validation.split='sim-dev'",
    )
    out = tmp_path / "i"
    config = _tiny(out, "iterations=50", *common)
    assert train(config, progress=False).step == 2
    assert [(r["step"], r["phase"]) for r in _rows(out)] == [("1", "train"), ("2", "train")]
    monkeypatch.setattr(train_module, "_float_outputs", real)
    resumed = train(dataclasses.replace(config, iterations=4), resume=True, progress=False)
    straight = train(_tiny(tmp_path / "s", "iterations=4", *common), progress=False)
    assert parameter_digest(resumed.model) == parameter_digest(straight.model)
    phases = [(r["step"], r["phase"]) for r in _rows(out)]
    assert phases == [
        ("1", "train"),
        ("2", "train"),
        ("2", "val"),
        ("3", "train"),
        ("4", "train"),
        ("4", "val"),
    ]
    ap = [k for k in _rows(out)[0] if k.startswith("ap40_")]

    def val_row(folder: Path, step: str) -> dict[str, str]:
        return next(r for r in _rows(folder) if r["phase"] == "val" and r["step"] == step)

    assert [val_row(out, "2")[k] for k in ap] == [val_row(tmp_path / "s", "2")[k] for k in ap]
    # resumed again from step 4, a validation step whose row is there: not measured twice
    train(dataclasses.replace(config, iterations=5), resume=True, progress=False)
    assert [r["step"] for r in _rows(out) if r["phase"] == "val"] == ["2", "4", "5"]


def test_a_signal_or_the_time_limit_in_the_last_step_is_a_finished_run(tmp_path, monkeypatch):
    """All iterations done: nothing to resume, so nothing "stopped" it, and its last validation runs; an
    interrupted step that validation would fall on skips it (the checkpoint first: a grace may be short)."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    real = train_module._float_outputs
    calls = []

    def signalling_at(n):
        def wrapper(raw):
            calls.append(1)
            if len(calls) == n:
                signal.raise_signal(signal.SIGINT)
            return real(raw)

        return wrapper

    common = ("validation.every=2", "validation.frames=2", "checkpoint_every=100")
    monkeypatch.setattr(train_module, "_float_outputs", signalling_at(3))
    done = train(_tiny(tmp_path / "last", "iterations=3", *common), progress=False)
    assert done.step == 3 and done.stopped is None
    assert ("3", "val") in [(r["step"], r["phase"]) for r in _rows(tmp_path / "last")]
    calls.clear()
    monkeypatch.setattr(train_module, "_float_outputs", signalling_at(2))
    cut = train(_tiny(tmp_path / "cut", "iterations=9", *common), progress=False)
    assert cut.step == 2 and cut.stopped == "SIGINT"
    assert [r["phase"] for r in _rows(tmp_path / "cut")] == ["train", "train"]  # step 2's validation skipped
    assert load_checkpoint(tmp_path / "cut" / "last.pt")[1].step == 2
    monkeypatch.setattr(train_module, "_float_outputs", real)
    limited = train(_tiny(tmp_path / "tl", "iterations=1", *common), progress=False, time_limit_s=1e-9)
    assert limited.step == 1 and limited.stopped is None


def test_cli_reports_an_interrupted_run_with_the_signals_status(tmp_path, monkeypatch, capsys):
    real = train_module._float_outputs

    def interrupting(raw):
        signal.raise_signal(signal.SIGINT)
        return real(raw)

    monkeypatch.setattr(train_module, "_float_outputs", interrupting)
    out = tmp_path / "cli int"  # a space: the command to paste quotes it (it was two arguments)
    argv = ["--out", str(out), "--iterations", "40", "--no-progress", *(f"--set={item}" for item in TINY)]
    assert main(argv) == 130  # as a shell reports Ctrl-C
    printed = capsys.readouterr().out
    assert "stopped by SIGINT after step 1" in printed and f"--out '{out}' --resume" in printed
    assert load_checkpoint(out / "last.pt")[1].step == 1


def test_non_finite_loss_stops_the_run(tmp_path):
    config = _tiny(tmp_path / "nan", "iterations=3")
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, lr=1e30))
    with pytest.raises(TrainError, match="not finite"):
        train(config, progress=False)


def test_a_run_whose_boxes_diverge_far_but_finite_stops_with_the_advice(tmp_path):
    """Corners finite but beyond the mean shift's bins (lr 1e4: ~1e9 m) passed the finite check, and the
    loss's mean shift raised its ValueError as a traceback; so did validation's post-processing on eval-mode
    outputs of 1e15 m after training steps that passed."""
    from model_export.train import DIVERGED_M, detect_frames

    with pytest.raises(
        TrainError, match=r"step \d+: .* boxes lie beyond 1e\+06 m \(it diverged\); lower optim\.lr"
    ):
        train(_tiny(tmp_path / "far", "iterations=5", "optim.lr=1e4"), progress=False)
    model = LaserNet(_tiny(tmp_path / "x").network)
    with torch.no_grad():
        model.head.bias.mul_(0).add_(10 * DIVERGED_M)  # every output, relative corners too, far off
    image = np.zeros((5, 16, 64), np.float32)
    image[4] = 1.0
    with pytest.raises(TrainError, match=r"boxes lie beyond 1e\+06 m in eval mode \(it diverged\)"):
        detect_frames(model, [image], torch.device("cpu"))


# ------------------------------------------------------------------------------------------ the CLI


def test_a_run_of_no_step_leaves_no_run_behind(tmp_path, capsys):
    """--iterations 0 left a config.toml and a metrics.csv of no rows (what reads as a run that began; its
    --resume found no last.pt) and said "step 0, run folder ..."."""
    out = tmp_path / "none"
    assert main(["--out", str(out), "--iterations", "0", "--no-progress", *(f"--set={i}" for i in TINY)]) == 0
    assert f"no step to run (iterations 0): nothing written to {out}" in capsys.readouterr().out
    assert not out.exists()


def test_cli_trains_and_reports(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text("iterations = 5\n", encoding="utf-8")
    parser = argparse.ArgumentParser()
    add_train_command(parser.add_subparsers(dest="command"))
    out = tmp_path / "cli"
    args = parser.parse_args(
        ["train", "--config", str(path), "--out", str(out), "--iterations", "2", "--no-progress"]
        + [f"--set={item}" for item in TINY]
    )
    assert args.handler(args) == 0
    assert "step 2" in capsys.readouterr().out
    assert load_checkpoint(out / "last.pt")[1].step == 2
    assert (
        main(
            ["--config", str(path), "--out", str(out), "--iterations", "3", "--resume", "--no-progress"]
            + [f"--set={item}" for item in TINY]
        )
        == 0
    )
    assert load_checkpoint(out / "last.pt")[1].step == 3
    # --resume alone goes on with the run's own config.toml (the defaults would differ: another network),
    # whether the folder comes from --out or from an `out` override
    assert main(["--out", str(out), "--iterations", "4", "--resume", "--no-progress"]) == 0
    assert load_checkpoint(out / "last.pt")[1].step == 4
    assert main([f"--set=out={str(out)!r}", "--iterations", "5", "--resume", "--no-progress"]) == 0
    assert load_checkpoint(out / "last.pt")[1].step == 5
    # without the folder's config.toml, the config its last.pt carries (not the defaults: another network)
    kept = (out / "config.toml").read_text(encoding="utf-8")
    (out / "config.toml").unlink()
    assert main(["--out", str(out), "--iterations", "6", "--resume", "--no-progress"]) == 0
    assert load_checkpoint(out / "last.pt")[1].step == 6
    rewritten = (out / "config.toml").read_text(encoding="utf-8")
    assert rewritten == kept.replace("iterations = 5", "iterations = 6")
    # a resume with nothing left to train says so, and leaves the run's config as it was
    saved = (out / "config.toml").read_text(encoding="utf-8")
    capsys.readouterr()
    assert main(["--out", str(out), "--iterations", "3", "--resume", "--no-progress"]) == 2
    assert "is at step 6 and iterations is 3: nothing to train" in capsys.readouterr().err
    assert (out / "config.toml").read_text(encoding="utf-8") == saved


def test_cli_time_limit_in_minutes(tmp_path, capsys):
    out = tmp_path / "limited"
    argv = ["--out", str(out), "--iterations", "40", "--time-limit", "1e-9", "--no-progress"]
    assert main(argv + [f"--set={item}" for item in TINY]) == 0
    assert "step 1," in capsys.readouterr().out
    assert load_checkpoint(out / "last.pt")[1].step == 1
    for bad in ("-1", "0", "nan"):
        assert main(["--out", str(tmp_path / "never"), "--time-limit", bad]) == 2
        assert f"--time-limit must be a number of minutes > 0, got {bad}" in capsys.readouterr().err


def test_cli_reports_config_errors(tmp_path, capsys):
    assert main(["--set", "optim.nope=1", "--out", str(tmp_path / "x")]) == 2
    assert "optim.nope" in capsys.readouterr().err
    # a file where the run folder goes: one line, as `lasernet train` (a traceback from torchrun's entry)
    (tmp_path / "afile").write_text("x")
    assert main(["--out", str(tmp_path / "afile"), "--no-progress", *(f"--set={item}" for item in TINY)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: {tmp_path / 'afile'} is a file: --out names the run's folder"
    ]
    assert main(["--set", "optim.nope=1", "--out", str(tmp_path / "x")]) == 2
    assert "optim.nope" in capsys.readouterr().err
    binary = tmp_path / "model.onnx"  # a file of another kind given as --config
    binary.write_bytes(bytes(range(256)))
    assert main(["--config", str(binary), "--out", str(tmp_path / "y")]) == 2
    assert f"{binary}: not valid TOML (not UTF-8 text" in capsys.readouterr().err


def test_cli_reports_ctrl_c_in_one_line(tmp_path, monkeypatch, capsys):
    """torchrun's entry: Ctrl-C while rank 0 simulates the validation split was a traceback from every
    rank; `lasernet train` says "interrupted" and exits 130."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "train", interrupted)
    assert main(["--out", str(tmp_path / "x"), "--no-progress", *(f"--set={item}" for item in TINY)]) == 130
    assert capsys.readouterr().err.strip() == "lasernet-train: interrupted"


def test_cli_parser_module_does_not_import_torch():
    code = "import sys, model_export.train_cli; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_whole_process_group_stops_a_run_with_loader_workers_cleanly(tmp_path, signum):
    """torchrun's agent (and a terminal's Ctrl-C) signals a rank's whole process group, its DataLoader
    workers too: the run still stops after its step with last.pt written, not with the loader's
    'worker killed by signal' error."""
    out = tmp_path / "pg"
    command = [
        sys.executable, "-m", "service.cli", "train", "--out", str(out), "--iterations", "100000",
        "--no-progress", *(f"--set={item}" for item in TINY_TRAINING), "--set=data.workers=1",
        "--set=checkpoint_every=100000", "--set=validation.every=0",
    ]  # fmt: skip
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "metrics.csv").is_file() or len((out / "metrics.csv").read_text().splitlines()) < 4:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run logged no steps"
            time.sleep(0.1)
        os.killpg(proc.pid, signum)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signum, stderr
    assert "DataLoader worker" not in stderr and "Traceback" not in stderr, stderr
    assert load_checkpoint(out / "last.pt")[1].step >= 3


def test_the_last_step_is_checkpointed_before_its_validation(tmp_path, monkeypatch):
    """A lease or a scheduler's grace that ends during the final validation (or a validation that
    fails) keeps the step: last.pt is written first."""

    def failing(*args, **kwargs):
        raise RuntimeError("the validation failed")

    monkeypatch.setattr(train_module, "validate", failing)
    out = tmp_path / "ckpt-first"
    config = _tiny(out, "iterations=3", "checkpoint_every=100", "validation.every=100", "validation.frames=2")
    with pytest.raises(RuntimeError, match="the validation failed"):
        train(config, progress=False)
    assert load_checkpoint(out / "last.pt")[1].step == 3


def test_rows_fall_on_multiples_of_log_every_after_a_resume_from_another_step(tmp_path):
    """A run stopped at step 3 (a time limit, a signal) and resumed logs at 5 and 10, not 8 and 13: so a
    later resume from a checkpoint (a multiple of checkpoint_every) keeps every row up to it."""
    out = tmp_path / "rows"
    train(_tiny(out, "iterations=3", "log_every=5", "checkpoint_every=100"), progress=False)
    train(_tiny(out, "iterations=12", "log_every=5", "checkpoint_every=100"), resume=True, progress=False)
    assert [int(r["step"]) for r in _rows(out) if r["phase"] == "train"] == [3, 5, 10, 12]


def test_a_run_whose_data_cannot_be_read_leaves_no_run_folder_behind(tmp_path, capsys):
    not_a_folder = tmp_path / "sweep.bin"
    not_a_folder.write_bytes(bytes(16))
    out = tmp_path / "run"
    sets = [*(f"--set={item}" for item in TINY_TRAINING), "--set=data.source='folder'"]
    code = main(
        [
            "--out",
            str(out),
            "--iterations",
            "2",
            "--no-progress",
            *sets,
            f"--set=data.folder={str(not_a_folder)!r}",
        ]
    )
    assert code == 2 and "sweep.bin" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


class _FailingLoss:
    """The loss of a run whose step ``fail_at`` (counted from 1) fails, as a first batch that does not
    fit in memory would."""

    def __init__(self, real: type, fail_at: int) -> None:
        self.real, self.fail_at, self.calls = real, fail_at, 0

    def __call__(self, *args, **kwargs):
        loss = self.real(*args, **kwargs)

        def forward(*a, **k):
            self.calls += 1
            if self.calls >= self.fail_at:
                raise RuntimeError("out of memory (simulated)")
            return loss(*a, **k)

        return forward


def test_a_fresh_run_that_fails_before_its_first_row_leaves_no_run_folder(tmp_path, monkeypatch):
    """A run folder holding config.toml and a metrics.csv of no rows reads as a run that began."""
    monkeypatch.setattr(train_module, "LaserNetLoss", _FailingLoss(train_module.LaserNetLoss, fail_at=1))
    out = tmp_path / "never-started"
    with pytest.raises(RuntimeError, match="out of memory"):
        train(_tiny(out, "iterations=3", "log_every=1"), progress=False)
    assert not out.exists()


def test_a_fresh_run_in_a_folder_of_ones_own_files_takes_away_only_what_it_wrote(tmp_path, monkeypatch):
    out = tmp_path / "mine"
    (out / "tb").mkdir(parents=True)
    (out / "notes.txt").write_text("kept", encoding="utf-8")
    (out / "tb" / "older.events").write_bytes(b"kept")
    monkeypatch.setattr(train_module, "LaserNetLoss", _FailingLoss(train_module.LaserNetLoss, fail_at=1))
    with pytest.raises(RuntimeError, match="out of memory"):
        train(_tiny(out, "iterations=3", "log_every=1"), progress=False)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [
        "notes.txt",
        "tb",
        "tb/older.events",
    ]
    # a config of one's own in the folder (given as --config) is rewritten by the run but not removed
    (out / "config.toml").write_text("# mine\n", encoding="utf-8")
    with pytest.raises(RuntimeError, match="out of memory"):
        train(_tiny(out, "iterations=3", "log_every=1"), progress=False)
    assert (out / "config.toml").is_file() and not (out / "metrics.csv").exists()


def test_a_run_that_fails_after_its_first_rows_keeps_them(tmp_path, monkeypatch):
    """The rows before a failure are how one sees why (a loss that grew before it diverged)."""
    monkeypatch.setattr(train_module, "LaserNetLoss", _FailingLoss(train_module.LaserNetLoss, fail_at=3))
    out = tmp_path / "failed-at-3"
    with pytest.raises(RuntimeError, match="out of memory"):
        train(_tiny(out, "iterations=5", "log_every=1", "checkpoint_every=100"), progress=False)
    assert [int(r["step"]) for r in _rows(out)] == [1, 2]
    assert (out / "config.toml").is_file()


def test_a_run_interrupted_while_simulating_its_validation_split_leaves_no_folder(tmp_path, monkeypatch):
    """The first run on a machine simulates the validation split (minutes): Ctrl-C then leaves nothing."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "load_validation_set", interrupted)
    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        train(_tiny(out, "iterations=3", "validation.every=2", "validation.frames=2"), progress=False)
    assert not out.exists()


def test_a_resumed_runs_validation_before_its_first_step_is_not_charged_to_the_time_limit(
    tmp_path, monkeypatch
):
    """The docstring says validation before the first step is not counted: a resumed run on a leased
    GPU that validates 300 frames first must still get its budget of steps (it got two)."""
    out = tmp_path / "resumed"
    train(_tiny(out, "iterations=2", "validation.every=0"), progress=False)

    class Clock:  # train's clock, on which each validation takes 100 s
        offset = 0.0

        def perf_counter(self) -> float:
            return time.perf_counter() + self.offset

        def __getattr__(self, name: str):
            return getattr(time, name)

    clock = Clock()
    real_validate = train_module.validate

    def slow_validate(*args, **kwargs):
        clock.offset += 100.0
        return real_validate(*args, **kwargs)

    monkeypatch.setattr(train_module, "time", clock)
    monkeypatch.setattr(train_module, "validate", slow_validate)
    config = _tiny(out, "iterations=4", "validation.every=2", "validation.frames=2")
    result = train(config, resume=True, progress=False, time_limit_s=50.0)
    assert (result.step, result.stopped) == (4, None)
    assert [int(r["step"]) for r in _rows(out) if r["phase"] == "val"] == [2, 4]  # the one before step 3
