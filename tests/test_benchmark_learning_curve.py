"""`benchmarks/learning_curve.py` (the model card's curve): resumed sessions and continued runs add up."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.benchmark_scripts import benchmark_script

HEADER = "step,phase,lr,total,elapsed_s,ap40_vehicle,ap40_pedestrian,ap40_bike\n"


@pytest.fixture(scope="module")
def curve():
    with benchmark_script("learning_curve") as module:
        yield module


def _run(folder: Path, rows: list[str]) -> Path:
    folder.mkdir()
    (folder / "metrics.csv").write_text(HEADER + "".join(r + "\n" for r in rows))
    return folder


def test_a_resume_and_a_continued_run_add_up(curve, tmp_path: Path, capsys) -> None:
    first = _run(
        tmp_path / "first",
        [
            "10,train,0.002,4.0,60,,,",
            "20,train,0.002,3.0,120,,,",
            "20,val,,,125,0.1,0.0,0.0",
            "30,train,0.001,2.0,30,,,",  # a resumed session counts from 0 again: 125 s + 30 s
        ],
    )
    then = _run(tmp_path / "then", ["5,train,0.0005,1.0,41,,,", "5,val,,,45,0.3,0.1,0.0"])
    train, val = curve.chain([curve.read_metrics(first), curve.read_metrics(then)])
    assert [(r["step"], r["elapsed_s"]) for r in train] == [(10, 60), (20, 120), (30, 155), (35, 196)]
    assert [(r["step"], r["ap40_vehicle"]) for r in val] == [(20, 0.1), (35, 0.3)]
    assert curve.main([str(first), "--then", str(then), "--png", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    # the continued run's validation: step 35, 196 s = 3.3 min, the mean loss of the rows since step 20
    assert "| 35 | 3.3 | 0.00050 | 1.500 | 30.0 | 10.0 | 0.0 |" in out
    assert "35 steps in 3.3 min" in out and (tmp_path / "c.png").is_file()


def test_a_session_marked_in_its_rows_is_told_apart_though_its_first_row_comes_late(
    curve, tmp_path: Path
) -> None:
    # A 90 s session, then a resumed one whose first row (its resume validation) is at 120 s: no drop of
    # elapsed_s tells it, its session column does. Rows of a file from before the column come first.
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.csv").write_text(
        HEADER.rstrip("\n")
        + ",session\n"
        + "10,train,0.002,4.0,50,,,,\n"  # written before the column existed: no session
        + "20,train,0.002,3.0,90,,,,2026-12-25T01:00:00.000000+00:00\n"
        + "20,val,,,120,0.1,0.0,0.0,2026-12-25T02:00:00.000000+00:00\n"
        + "30,train,0.001,2.0,630,,,,2026-12-25T02:00:00.000000+00:00\n"
    )
    train, val = curve.read_metrics(folder)
    # three sessions: the unmarked one (50 s), the first marked one (a resume of the old file: 90 s), the
    # second marked one, which starts at its validation row
    assert [(r["step"], r["elapsed_s"]) for r in train] == [(10, 50), (20, 140), (30, 770)]
    assert [(r["step"], r["elapsed_s"]) for r in val] == [(20, 260)]


def test_validations_on_two_splits_are_told_apart_and_warned_of(curve, tmp_path: Path, capsys) -> None:
    header = HEADER.rstrip("\n") + ",val_split,val_frames\n"
    run = tmp_path / "switched"
    run.mkdir()
    rows = [
        "10,train,0.002,4.0,60,,,,,",
        "10,val,,,65,0.2,0.1,0.0,sim-dev-v2,100",
        "20,train,0.002,3.0,120,,,,,",
        "20,val,,,125,0.4,0.1,0.0,sim-val-v2,500",
    ]
    (run / "metrics.csv").write_text(header + "".join(r + "\n" for r in rows))
    _, val = curve.read_metrics(run)
    assert [r["validated_on"] for r in val] == ["sim-dev-v2, 100 frames", "sim-val-v2, 500 frames"]
    assert curve.validated_on(val) == ["sim-dev-v2", "sim-val-v2"]
    assert curve.main([str(run)]) == 0
    captured = capsys.readouterr()
    assert "| 10 | 1.0 | 0.00200 | 4.000 | 20.0 | 10.0 | 0.0 | sim-dev-v2, 100 frames |" in captured.out
    assert "| 20 | 2.0 | 0.00200 | 3.000 | 40.0 | 10.0 | 0.0 | sim-val-v2, 500 frames |" in captured.out
    assert "measured on 2 kinds of data" in captured.err

    # the rows of a file from before the columns, continued by a run that records them
    older = _run(tmp_path / "older", ["10,train,0.002,4.0,60,,,", "10,val,,,65,0.2,0.1,0.0"])
    _, val = curve.chain([curve.read_metrics(older), curve.read_metrics(run)])
    assert curve.table([], val).splitlines()[2].endswith("| not recorded |")
    assert curve.main([str(older)]) == 0
    captured = capsys.readouterr()
    assert (
        "validated on" not in captured.out and captured.err == ""
    )  # nothing recorded: no column, no warning


def test_the_loss_curve_is_a_running_mean_on_a_scale_that_shows_it(curve, rng) -> None:
    values = list(rng.normal(1.0, 2.0, 57))
    values[13] = float("nan")  # a row without a loss (a resume's first) is skipped, not averaged in
    smooth, log = curve.loss_curve(values)
    finite = [v for v in values if v == v]
    k = 0
    for value, got in zip(values, smooth, strict=True):
        if value != value:
            assert got != got
            continue
        k += 1
        window = finite[max(0, k - curve.SMOOTH) : k]
        assert got == pytest.approx(sum(window) / len(window))
    assert log is (min(v for v in smooth if v == v) > 0)
    assert curve.loss_curve([3.0, 2.0, 1.0])[1] is True
    assert curve.loss_curve([3.0, -2.0, -1.0])[1] is False  # a negative mean: linear
    assert curve.loss_curve([]) == ([], False)


def test_a_folder_without_metrics_is_an_error(curve, tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        curve.main([str(tmp_path)])


def _run_and_table(curve, folder: Path, columns: str, rows: list[str], capsys) -> str:
    """``lasernet train``'s metrics.csv with HEADER's columns and then ``columns``, in a new run folder;
    the script's table of it (a PNG written too)."""
    folder.mkdir()
    (folder / "metrics.csv").write_text(
        HEADER.rstrip("\n") + columns + "\n" + "".join(r + "\n" for r in rows)
    )
    assert curve.main([str(folder), "--png", str(folder / "curve.png")]) == 0
    assert (folder / "curve.png").stat().st_size > 0
    return capsys.readouterr().out


def test_mirrored_validation_columns_join_the_table_and_the_plot(curve, tmp_path: Path, capsys) -> None:
    run = tmp_path / "mirrored"
    columns = ",val_split,val_frames,ap40_vehicle_mirrored,ap40_pedestrian_mirrored,ap40_bike_mirrored"
    rows = ["10,train,0.002,4.0,60,,,,,,,,", "10,val,,,65,0.2,0.15,0.0,sim-dev-v2,50,0.25,0.1,0.0"]
    out = _run_and_table(curve, run, columns, rows, capsys)
    assert "| vehicle, mirrored | pedestrian, mirrored | bike, mirrored | validated on |" in out
    row = "| 10 | 1.0 | 0.00200 | 4.000 | 20.0 | 15.0 | 0.0 | 25.0 | 10.0 | 0.0 | sim-dev-v2, 50 frames |"
    assert row in out
    # without the columns, the table keeps its shape
    _, val = curve.read_metrics(run)
    assert [group[0] for group in curve.extra_ap(val)] == ["_mirrored"]
    assert curve.extra_ap([{k: v for k, v in r.items() if "mirrored" not in k} for r in val]) == []


def test_side_quarter_columns_join_the_table_after_the_mirrored_ones(curve, tmp_path: Path, capsys) -> None:
    columns = ",val_split,val_frames,ap40_vehicle_mirrored,ap40_pedestrian_mirrored,ap40_bike_mirrored,"
    columns += "consistency,ap40_vehicle_sides,ap40_pedestrian_sides,ap40_bike_sides"
    rows = ["10,train,0.002,4.0,60,,,,,,,,,,,,", "10,val,,,65,0.2,0.15,0.0,sim-dev-v2,50,,,,,0.4,0.05,0.01"]
    out = _run_and_table(curve, tmp_path / "sides", columns, rows, capsys)
    both = [
        "10,train,0.002,4.0,60,,,,,,,,,,,,",
        "10,val,,,65,0.2,0.15,0.0,sim-dev-v2,50,0.3,0.2,0.1,,0.4,0.05,0.01",
    ]
    table = _run_and_table(curve, tmp_path / "both", columns, both, capsys)
    assert "| bike, mirrored | vehicle, sides | pedestrian, sides | bike, sides | validated on |" in table
    assert "| 0.0 | 30.0 | 20.0 | 10.0 | 40.0 | 5.0 | 1.0 | sim-dev-v2, 50 frames |" in table
    # no mirrored values in the file: only the sides' columns are added
    assert "| bike AP@40 | vehicle, sides | pedestrian, sides | bike, sides | validated on |" in out
    assert (
        "| 10 | 1.0 | 0.00200 | 4.000 | 20.0 | 15.0 | 0.0 | 40.0 | 5.0 | 1.0 | sim-dev-v2, 50 frames |" in out
    )
