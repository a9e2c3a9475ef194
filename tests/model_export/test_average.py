"""`lasernet average`: the weight mean against an element-by-element reference, the BatchNorm statistics
against the batches' own, the averaged checkpoint (loads, exports, says what it came from) and refusals."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.average import average_checkpoints, average_state_dicts, recalibrate_batchnorm
from model_export.checkpoint import load_checkpoint
from model_export.network import LaserNet, LaserNetConfig
from model_export.train import train
from model_export.train_config import load_train_config
from tests.model_export.tiny_training import TINY_TRAINING
from tests.model_fixtures import random_range_images


def _random_state(generator: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        "conv.weight": torch.randn(3, 2, 1, 1, generator=generator),
        "bn.running_var": torch.rand(3, generator=generator, dtype=torch.float64),
        "bn.num_batches_tracked": torch.randint(0, 100, (), generator=generator),
    }


def test_average_state_dicts_is_the_elementwise_mean():
    generator = torch.Generator().manual_seed(0)
    states = [_random_state(generator) for _ in range(3)]
    averaged = average_state_dicts(states)
    for key in ("conv.weight", "bn.running_var"):
        assert averaged[key].dtype == states[0][key].dtype and averaged[key].shape == states[0][key].shape
        values = [s[key].flatten().tolist() for s in states]
        expected = [sum(column) / len(column) for column in zip(*values, strict=True)]
        assert averaged[key].flatten().tolist() == pytest.approx(expected, rel=1e-6)
    # a count is not a measurement: the last state's
    assert int(averaged["bn.num_batches_tracked"]) == int(states[-1]["bn.num_batches_tracked"])
    # one state averages to itself
    single = average_state_dicts(states[:1])
    assert all(torch.equal(single[k], states[0][k]) for k in states[0])


def test_average_state_dicts_refuses_states_of_other_shapes():
    generator = torch.Generator().manual_seed(1)
    a, b = _random_state(generator), _random_state(generator)
    with pytest.raises(ValueError, match="at least one"):
        average_state_dicts([])
    with pytest.raises(ValueError, match="other parameters"):
        average_state_dicts([a, {k: v for k, v in b.items() if k != "conv.weight"}])
    with pytest.raises(ValueError, match=r"conv\.weight"):
        average_state_dicts([a, {**b, "conv.weight": torch.zeros(4, 2, 1, 1)}])


def _small_net() -> LaserNet:
    torch.manual_seed(0)
    return LaserNet(LaserNetConfig(channels=(4, 4, 8), extraction_blocks=1, aggregation_blocks=1))


def test_recalibrated_batchnorm_holds_the_mean_of_the_batches_statistics():
    model = _small_net()
    first_bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    momentum = first_bn.momentum
    rng = np.random.default_rng(0)
    batches = [torch.from_numpy(random_range_images(rng, 2, 8, 32)) for _ in range(3)]
    inputs: list[torch.Tensor] = []
    hook = first_bn.register_forward_hook(lambda module, args, output: inputs.append(args[0].detach()))
    model.train()
    assert recalibrate_batchnorm(model, iter(batches)) == 6
    hook.remove()
    assert not model.training and first_bn.momentum == momentum
    # The reference: per batch, each channel's mean and unbiased variance over (B, H, W); then their mean.
    means, variances = [], []
    for x in inputs:
        values = x.permute(1, 0, 2, 3).reshape(x.shape[1], -1).double()
        means.append(values.mean(dim=1))
        variances.append(values.var(dim=1, unbiased=True))
    torch.testing.assert_close(
        first_bn.running_mean.double(), torch.stack(means).mean(0), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(
        first_bn.running_var.double(), torch.stack(variances).mean(0), rtol=1e-5, atol=1e-6
    )


def test_recalibrating_over_no_frames_keeps_the_statistics():
    model = _small_net()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert recalibrate_batchnorm(model, []) == 0
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny training run with checkpoints step_1.pt … step_4.pt."""
    out = tmp_path_factory.mktemp("average") / "run"
    config = load_train_config(
        None, [*TINY_TRAINING, "batch_size=2", "iterations=4", "checkpoint_every=1", f"out={str(out)!r}"]
    )
    train(config, progress=False)
    return out


def _steps(run: Path, *steps: int) -> list[Path]:
    return [run / f"step_{s}.pt" for s in steps]


def _is_running_statistic(key: str) -> bool:
    return key.endswith(("running_mean", "running_var", "num_batches_tracked"))


def test_averaged_checkpoint_holds_the_mean_weights_and_fresh_batchnorm(run, tmp_path):
    paths = _steps(run, 2, 3, 4)
    result = average_checkpoints(paths, tmp_path / "avg.pt", batchnorm_frames=4, seed=5, progress=False)
    assert result.steps == (2, 3, 4) and result.batchnorm_frames == 4
    model, state = load_checkpoint(tmp_path / "avg.pt")
    sources = [load_checkpoint(p)[0].state_dict() for p in paths]
    averaged = model.state_dict()
    for key, value in averaged.items():
        if not _is_running_statistic(key):
            torch.testing.assert_close(value, sum(s[key] for s in sources) / 3, rtol=1e-5, atol=1e-7)
    # the statistics are the averaged network's own, not the checkpoints' mean
    plain = average_state_dicts(sources)
    assert any(not torch.allclose(averaged[k], plain[k]) for k in averaged if k.endswith("running_mean"))
    assert state.step == 4 and state.optimizer is None
    assert state.extra["averaged_from"] == [
        {"file": p.name, "step": s} for p, s in zip(paths, (2, 3, 4), strict=True)
    ]
    assert state.extra["batchnorm"] == {"frames": 4, "seed": 5}
    assert "train_config" in state.extra and "scheduler" not in state.extra and "torch_rng" not in state.extra
    # whole batches of the run's size (2), or of the size asked for
    assert (
        average_checkpoints(paths, tmp_path / "b.pt", batchnorm_frames=3, progress=False).batchnorm_frames
        == 4
    )
    three = average_checkpoints(paths, tmp_path / "c.pt", batchnorm_frames=3, batch_size=3, progress=False)
    assert three.batchnorm_frames == 3
    # the same frames give the same statistics; another seed, others
    again = average_checkpoints(paths, tmp_path / "again.pt", batchnorm_frames=4, seed=5, progress=False)
    other = average_checkpoints(paths, tmp_path / "other.pt", batchnorm_frames=4, seed=6, progress=False)
    again_state = load_checkpoint(again.out)[0].state_dict()
    other_state = load_checkpoint(other.out)[0].state_dict()
    assert all(torch.equal(averaged[k], again_state[k]) for k in averaged)
    assert any(not torch.equal(averaged[k], other_state[k]) for k in averaged if k.endswith("running_var"))


def test_no_batchnorm_frames_keeps_the_mean_of_the_checkpoints_statistics(run, tmp_path):
    paths = _steps(run, 1, 4)
    average_checkpoints(paths, tmp_path / "plain.pt", batchnorm_frames=0, progress=False)
    model, state = load_checkpoint(tmp_path / "plain.pt")
    sources = [load_checkpoint(p)[0].state_dict() for p in paths]
    expected = average_state_dicts(sources)
    assert all(torch.allclose(model.state_dict()[k], expected[k]) for k in expected)
    assert state.extra["batchnorm"] == {"frames": 0, "seed": None}


def test_the_latest_checkpoint_gives_the_step_whatever_the_order(run, tmp_path):
    # a shell glob sorts step_10000.pt before step_9000.pt
    average_checkpoints(_steps(run, 4, 2, 3), tmp_path / "any.pt", batchnorm_frames=0, progress=False)
    model, state = load_checkpoint(tmp_path / "any.pt")
    assert state.step == 4
    in_order = load_checkpoint(
        average_checkpoints(
            _steps(run, 2, 3, 4), tmp_path / "ordered.pt", batchnorm_frames=0, progress=False
        ).out
    )[0]
    for key, value in model.state_dict().items():
        if not _is_running_statistic(key):
            torch.testing.assert_close(value, in_order.state_dict()[key], rtol=1e-6, atol=1e-8)


def test_averaging_refuses_one_checkpoint_and_checkpoints_of_two_networks(run, tmp_path):
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints(_steps(run, 4), tmp_path / "x.pt", progress=False)
    with pytest.raises(ValueError, match="given twice"):
        average_checkpoints([*_steps(run, 3, 4), run / "." / "step_3.pt"], tmp_path / "x.pt", progress=False)
    # a glob of the run's folder: last.pt is step_4.pt again, which would count the last step twice
    with pytest.raises(ValueError, match=r"step_4\.pt and .*last\.pt hold the same weights \(step 4\)"):
        average_checkpoints([*_steps(run, 3, 4), run / "last.pt"], tmp_path / "x.pt", progress=False)
    not_a_checkpoint = tmp_path / "model.onnx"
    not_a_checkpoint.write_bytes(b"\x08\x07onnx, not torch")
    with pytest.raises(ValueError, match="is not a LaserNet checkpoint"):
        average_checkpoints([*_steps(run, 4), not_a_checkpoint], tmp_path / "x.pt", progress=False)
    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)  # torch.load would block until a writer came
    with pytest.raises(ValueError, match=r"fifo.pt is not a regular file \(a pipe or a device\)"):
        average_checkpoints([*_steps(run, 4), fifo], tmp_path / "x.pt", progress=False)
    wider = tmp_path / "wider"
    config = load_train_config(
        None,
        [
            *TINY_TRAINING,
            "network.channels=[8, 8, 16]",
            "iterations=1",
            "checkpoint_every=1",
            f"out={str(wider)!r}",
        ],
    )
    train(config, progress=False)
    with pytest.raises(ValueError, match="network config differs"):
        average_checkpoints([*_steps(run, 4), wider / "step_1.pt"], tmp_path / "x.pt", progress=False)
    assert not (tmp_path / "x.pt").exists()


def test_checkpoints_of_runs_on_other_data_average_with_a_warning(run, tmp_path, capsys):
    other = tmp_path / "other"
    config = load_train_config(
        None,
        [*TINY_TRAINING, "data.seed=5", "iterations=1", "checkpoint_every=1", f"out={str(other)!r}"],
    )
    train(config, progress=False)
    capsys.readouterr()
    average_checkpoints(
        [*_steps(run, 4), other / "step_1.pt"], tmp_path / "mixed.pt", batchnorm_frames=0, progress=False
    )
    assert "was trained on other data" in capsys.readouterr().err
    average_checkpoints(_steps(run, 3, 4), tmp_path / "same.pt", batchnorm_frames=0, progress=False)
    assert capsys.readouterr().err == ""
    # a resume may change the simulator's worker count (resume itself allows it): the same frames
    payload = torch.load(_steps(run, 4)[0], weights_only=True)
    payload["extra"]["train_config"]["data"]["workers"] += 3
    resumed = tmp_path / "resumed_step_4.pt"
    torch.save(payload, resumed)
    average_checkpoints(
        [*_steps(run, 3), resumed], tmp_path / "workers.pt", batchnorm_frames=0, progress=False
    )
    assert capsys.readouterr().err == ""
    # a key at its default, written in one checkpoint and absent from another (one saved before the
    # key existed, say): the same frames, as a resume reads them
    payload = torch.load(_steps(run, 4)[0], weights_only=True)
    del payload["extra"]["train_config"]["data"]["vulnerable_draws"]
    older = tmp_path / "older_step_4.pt"
    torch.save(payload, older)
    average_checkpoints([*_steps(run, 3), older], tmp_path / "older.pt", batchnorm_frames=0, progress=False)
    assert capsys.readouterr().err == ""


def test_cli_averages_and_the_export_takes_the_result(run, tmp_path, capsys):
    from model_export.export import export_onnx
    from service.cli import main  # through the real `lasernet` entry point
    from service.detector import Detector

    out = tmp_path / "avg.pt"
    argv = ["average", *map(str, _steps(run, 3, 4)), "--out", str(out), "--batchnorm-frames", "2", "--quiet"]
    assert main(argv) == 0
    assert "mean of 2 checkpoints (steps 3, 4), BatchNorm over 2 frames" in capsys.readouterr().out
    metadata = export_onnx(out, tmp_path / "avg.onnx")
    assert (metadata.height, metadata.width) == (16, 64)  # the run's image, from the kept train_config
    Detector(tmp_path / "avg.onnx")  # loads, and its warm-up runs the averaged network
    # a refusal is an error message and status 2, not a traceback
    assert main(["average", str(_steps(run, 4)[0]), "--out", str(tmp_path / "one.pt")]) == 2
    assert "at least two checkpoints" in capsys.readouterr().err
    assert main(["average", str(tmp_path / "missing.pt"), str(out), "--out", str(tmp_path / "m.pt")]) == 2
    assert f"checkpoint {tmp_path / 'missing.pt'} does not exist" in capsys.readouterr().err  # no [Errno 2]
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    assert main(["average", str(text), str(out), "--out", str(tmp_path / "t.pt")]) == 2
    assert "is not a LaserNet checkpoint" in capsys.readouterr().err
    # an .onnx name for a torch checkpoint would mislead lasernet serve and export alike
    assert main(["average", *map(str, _steps(run, 3, 4)), "--out", str(tmp_path / "averaged.onnx")]) == 2
    assert "name it *.pt" in capsys.readouterr().err and not (tmp_path / "averaged.onnx").exists()
    # an --out it could not write is refused before the averaging, and leaves nothing behind
    (tmp_path / "a-dir.pt").mkdir()
    for where, words in (
        (tmp_path / "nowhere" / "avg.pt", "does not exist"),
        (tmp_path / "a-dir.pt", "is a directory"),
    ):
        assert main(["average", *map(str, _steps(run, 3, 4)), "--out", str(where), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not list(tmp_path.glob("**/*.tmp"))
    # nor over one of its inputs, or a run's last.pt (the average could not resume the run)
    steps = list(map(str, _steps(run, 3, 4)))
    for where in (steps[0], str(Path(steps[0]).parent / "last.pt")):
        before = Path(where).read_bytes() if Path(where).is_file() else None
        assert main(["average", *steps, "--out", where, "--quiet"]) == 2
        assert "is a checkpoint of the run" in capsys.readouterr().err
        assert (Path(where).read_bytes() if Path(where).is_file() else None) == before


def test_batchnorm_progress_counts_to_the_whole_batches_it_takes(run, tmp_path, monkeypatch):
    """5 frames in batches of 4 take 8 (whole batches): the line counts to 8, not '8/5 frames'."""
    import model_export.average as average_module
    from tests.service.test_progress import FakeStream

    log = FakeStream(terminal=False)
    monkeypatch.setattr(average_module.sys, "stderr", log)
    average_checkpoints(_steps(run, 3, 4), tmp_path / "a.pt", batchnorm_frames=5, batch_size=4)
    assert "8/8" in log.getvalue() and "/5" not in log.getvalue(), log.getvalue()


def test_a_frozen_trunk_s_batchnorm_statistics_are_kept_not_estimated_again(run, tmp_path, capsys):
    """With freeze_trunk every BatchNorm layer kept the trunk's statistics and the prediction layer was
    fitted to them: averaging keeps them (they are the same in every checkpoint) instead of shifting
    them under the layer."""
    frozen = tmp_path / "frozen"
    config = load_train_config(
        None,
        [*TINY_TRAINING, "batch_size=2", "iterations=2", "checkpoint_every=1", f"out={str(frozen)!r}",
         f"init_trunk_from={str(run / 'step_4.pt')!r}", "freeze_trunk=true"],
    )  # fmt: skip
    train(config, progress=False)
    result = average_checkpoints(
        [frozen / "step_1.pt", frozen / "step_2.pt"], tmp_path / "avg.pt", batchnorm_frames=4, progress=False
    )
    assert result.batchnorm_frames == 0 and "freeze_trunk" in capsys.readouterr().err
    averaged = load_checkpoint(tmp_path / "avg.pt")[0].state_dict()
    trunk = load_checkpoint(run / "step_4.pt")[0].state_dict()
    for key, value in averaged.items():
        if _is_running_statistic(key):
            assert torch.equal(value, trunk[key]), key
