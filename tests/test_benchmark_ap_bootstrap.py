"""`benchmarks/ap_bootstrap.py`: the weighted AP against the AP of repeated detections, the records against
`lasernet evaluate`'s AP, a resample against the evaluation of the frames copied, and a real run."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from model_export.evaluation import EvalConfig, evaluate, interpolated_ap, precision_recall_curve
from tests.benchmark_scripts import BENCHMARKS, benchmark_script
from tests.eval_frames import random_eval_frame

NAMES = ("vehicle", "pedestrian", "bike")


@pytest.fixture(scope="module")
def boot():
    with benchmark_script("ap_bootstrap") as module:
        yield module


@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_weighted_ap_is_the_ap_of_the_detections_repeated(boot, rng, n):
    score = np.round(rng.random(n), 2)  # two decimals: ties
    tp = rng.random(n) < 0.4
    weight = rng.integers(0, 4, n)
    num_gt = int(tp.sum()) + 5
    order = np.argsort(-score, kind="stable")
    got = boot.weighted_ap40(score[order], tp[order], weight[order].astype(float), float(num_gt * 2))
    precision, recall, _ = precision_recall_curve(np.repeat(score, weight), np.repeat(tp, weight), num_gt * 2)
    assert got == pytest.approx(interpolated_ap(precision, recall, 40), abs=1e-12)
    assert np.isnan(boot.weighted_ap40(score[order], tp[order], weight[order].astype(float), 0.0))


def _frames(rng, count=40):
    return [random_eval_frame(rng, score_decimals=2) for _ in range(count)]


def test_records_give_evaluates_ap_and_a_resample_the_ap_of_the_frames_copied(boot, rng):
    config = EvalConfig(class_names=NAMES, difficulty=False)
    frames = _frames(rng)
    gts, dets = [g for g, _ in frames], [d for _, d in frames]
    result = evaluate(gts, dets, config)
    counts = rng.integers(0, 3, len(frames))
    copied = [i for i, k in enumerate(counts) for _ in range(k)]
    resampled = evaluate([gts[i] for i in copied], [dets[i] for i in copied], config)
    for c, name in enumerate(NAMES):
        records = boot.sorted_records(boot.records(gts, dets, c, config))
        assert boot.resampled_ap(records, np.ones(len(frames), np.int64)) == pytest.approx(
            result.get(name).ap40, abs=1e-12
        )
        assert boot.resampled_ap(records, counts) == pytest.approx(resampled.get(name).ap40, abs=1e-12)
        assert int(records.num_gt.sum()) == result.get(name).num_gt
    assert result.get("vehicle").num_tp > 0 and result.get("vehicle").num_fp > 0


def test_the_bootstrap_is_paired(boot, rng):
    config = EvalConfig(class_names=NAMES, difficulty=False)
    frames = _frames(rng, 30)
    gts, dets = [g for g, _ in frames], [d for _, d in frames]
    records = [boot.records(gts, dets, c, config) for c in range(3)]
    # a model and itself: the same AP in every resample, though the resamples' AP varies
    draws = boot.bootstrap([records, records], len(frames), 50, seed=1)
    assert draws.shape == (50, 2, 3)
    assert np.array_equal(draws[:, 0], draws[:, 1], equal_nan=True)
    assert np.nanstd(draws[:, 0, 0]) > 0
    # the same seed, the same resamples
    assert np.array_equal(draws, boot.bootstrap([records, records], len(frames), 50, seed=1), equal_nan=True)


def test_joined_records_score_a_frame_and_its_second_scoring_as_one_frame(boot, rng):
    """--both-orientations: frame f's two scorings joined are, for AP and for every resample, the 2F frames
    evaluated together with frame f and frame F + f always drawn alike."""
    config = EvalConfig(class_names=NAMES, difficulty=False)
    one, two = _frames(rng, 25), _frames(rng, 25)
    gts, dets = [g for g, _ in one + two], [d for _, d in one + two]
    counts = rng.integers(0, 3, 25)
    copied = [i + 25 * half for half in range(2) for i, n in enumerate(counts) for _ in range(n)]
    together = evaluate(gts, dets, config)
    resampled = evaluate([gts[i] for i in copied], [dets[i] for i in copied], config)
    for c, name in enumerate(NAMES):
        halves = [
            boot.records(gts[h * 25 : (h + 1) * 25], dets[h * 25 : (h + 1) * 25], c, config) for h in (0, 1)
        ]
        joined = boot.sorted_records(boot.joined_records(*halves))
        assert boot.resampled_ap(joined, np.ones(25, np.int64)) == pytest.approx(
            together.get(name).ap40, abs=1e-12
        )
        assert boot.resampled_ap(joined, counts) == pytest.approx(resampled.get(name).ap40, abs=1e-12)
        assert int(joined.num_gt.sum()) == together.get(name).num_gt
    empty = boot.ClassRecords(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool), np.zeros(3, np.int64))
    assert boot.joined_records(empty, empty).frame.size == 0


def test_a_class_without_objects_in_some_resamples_leaves_them_out(boot):
    full = np.array([[0.5, 0.2], [0.6, 0.1]])
    draws = np.tile(full, (10, 1, 1)).astype(float)
    draws[:3, :, 1] = np.nan  # three resamples drew no object of the second class
    text = boot.table(["a", "b"], ["car", "bike"], full, draws)
    assert "nan" not in text.split("\n\n")[0]
    assert "resamples without an object of a class, left out of its intervals: bike 3" in text
    assert "| b | 60.00 [60.00, 60.00]; Δ +10.00 [+10.00, +10.00], above in 100% |" in text


def test_resamples_where_two_models_tie_are_counted_apart_from_above(boot):
    full = np.array([[0.5], [0.5]])
    draws = np.tile(full, (10, 1, 1)).astype(float)
    draws[:4, 1, 0] += 0.1  # better in 4 resamples, the same AP in the other 6
    text = boot.table(["a", "b"], ["car"], full, draws)
    assert "above in 40%, tied in 60% |" in text.splitlines()[3]
    draws[4:, 1, 0] -= 0.1  # below in those 6: no tie, and none said
    text = boot.table(["a", "b"], ["car"], full, draws)
    assert "above in 40% |" in text.splitlines()[3] and "tied" not in text


def test_against_previous_compares_each_model_with_the_row_above(boot):
    full = np.array([[0.5], [0.7], [0.6]])
    draws = np.tile(full, (10, 1, 1)).astype(float)
    draws[:5, 1, 0] += 0.05  # the second model better still in half the resamples
    first, previous = (
        boot.table(["a", "b", "c"], ["car"], full, draws, against) for against in ("first", "previous")
    )
    assert "| c | 60.00 [60.00, 60.00]; Δ +10.00 [+10.00, +10.00], above in 100% |" in first
    assert "| c | 60.00 [60.00, 60.00]; Δ -10.00 [-15.00, -10.00], above in 0% |" in previous
    # the second row's reference is the first model either way
    b_rows = {t.splitlines()[3] for t in (first, previous)}
    assert len(b_rows) == 1 and "Δ +20.00" in b_rows.pop()


def test_a_real_run(tiny_model_path, monkeypatch, tmp_path):
    """The script end to end on simulated frames with a tiny random model against itself."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    models = ["--model", str(tiny_model_path)] * 2
    run = subprocess.run(
        [sys.executable, str(BENCHMARKS / "ap_bootstrap.py"), *models, "--frames", "3", "--resamples", "20"],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    assert "paired bootstrap on the first 3 frames of sim-val" in run.stdout
    # the same file twice: named by its path, not its name alone
    rows = [line for line in run.stdout.splitlines() if line.startswith(f"| {tiny_model_path} |")]
    assert len(rows) == 2
    assert "Δ +0.00 [+0.00, +0.00], above in 0%, tied in 100%" in rows[1]


SHIPPED_FP32 = BENCHMARKS.parent / "models" / "lasernet-fp32.onnx"


def _shipped_run(frames: int, *extra: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """The script on the first ``frames`` frames with the shipped fp32 model and ``extra`` arguments, its
    output captured."""
    script = str(BENCHMARKS / "ap_bootstrap.py")
    command = [sys.executable, script, "--model", str(SHIPPED_FP32), "--frames", str(frames), *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=600, check=check)


def _shipped_rows(frames: int, *extra: str) -> dict[str, list[str]]:
    """The script on the shipped fp32 model, 20 resamples: its table's rows, in order, as name → cells."""
    run = _shipped_run(frames, "--resamples", "20", *extra)
    lines = [line for line in run.stdout.splitlines() if line.startswith("| lasernet-fp32.onnx")]
    return {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in lines}


def _vehicle_ap(cells: list[str]) -> float:
    return float(cells[0].split()[0])


def test_variants_post_process_the_first_models_network_run_with_overrides(monkeypatch, tmp_path):
    """The shipped fp32 model on 3 simulated frames: a variant that repeats the model's own settings scores
    the same, one that leaves no pixel foreground scores nothing (the one threshold for every class, whatever
    per-class thresholds the model carries), and a mistyped field is refused."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    rows = _shipped_rows(3, "--variant", "iterations=3", "--variant", "probability_threshold=0.999")
    assert list(rows) == [
        "lasernet-fp32.onnx",
        "lasernet-fp32.onnx [iterations=3]",
        "lasernet-fp32.onnx [probability_threshold=0.999]",
    ]
    vehicle = {name: _vehicle_ap(cells) for name, cells in rows.items()}
    assert vehicle["lasernet-fp32.onnx"] > 0
    # iterations=3 is the shipped model's own setting: every class and the mean exactly as its own row
    assert vehicle["lasernet-fp32.onnx [iterations=3]"] == vehicle["lasernet-fp32.onnx"]
    same = rows["lasernet-fp32.onnx [iterations=3]"]
    assert all("Δ +0.00 [+0.00, +0.00]" in cell or "Δ +nan" in cell for cell in same[:4]), same
    assert vehicle["lasernet-fp32.onnx [probability_threshold=0.999]"] == 0.0
    refused = _shipped_run(3, "--variant", "bin_siz=0.5", check=False)
    assert refused.returncode == 2
    assert "--variant 'bin_siz=0.5': unknown post-processing field 'bin_siz'" in refused.stderr
    # a missing model is a usage error too, not a traceback
    missing = [sys.executable, str(BENCHMARKS / "ap_bootstrap.py"), "--model", str(tmp_path / "none.onnx")]
    refused = subprocess.run(missing, capture_output=True, text=True, timeout=600, check=False)
    assert refused.returncode == 2 and "none.onnx does not exist" in refused.stderr
    # a seed numpy refuses: a traceback after the detection passes (minutes at the default 500 frames)
    refused = subprocess.run(
        [*missing, "--seed", "-1"], capture_output=True, text=True, timeout=600, check=False
    )
    assert refused.returncode == 2 and "--seed must be ≥ 0" in refused.stderr


def test_the_mirrored_row_scores_the_mirrored_sweeps_against_the_same_objects(boot, monkeypatch, tmp_path):
    """The shipped fp32 model finds the vehicles of mirrored sweeps about as well as of the sweeps: only
    if the detections are mirrored back (a box left at −y matches nothing at +y). The row comes last."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    rows = _shipped_rows(4, "--variant", "iterations=3", "--mirror")
    assert list(rows) == [
        "lasernet-fp32.onnx",
        "lasernet-fp32.onnx [iterations=3]",
        "lasernet-fp32.onnx [mirrored]",
    ]
    vehicle = [_vehicle_ap(cells) for cells in rows.values()]
    assert vehicle[0] > 20 and vehicle[2] > 0.5 * vehicle[0], vehicle


def test_both_orientations_score_every_row_on_the_sweeps_and_their_mirror_images(boot, monkeypatch, tmp_path):
    """Every row, variants included, is scored on both orientations; a variant that repeats the model's own
    settings scores as the model does on both, and --mirror (one orientation's row) is refused beside it."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    rows = _shipped_rows(4, "--variant", "iterations=3", "--both-orientations")
    assert list(rows) == [
        "lasernet-fp32.onnx [both orientations]",
        "lasernet-fp32.onnx [iterations=3] [both orientations]",
    ]
    vehicle = [_vehicle_ap(cells) for cells in rows.values()]
    assert vehicle[0] > 20 and vehicle[1] == vehicle[0], vehicle
    refused = _shipped_run(4, "--mirror", "--both-orientations", check=False)
    assert refused.returncode == 2 and "--both-orientations scores every row on both" in refused.stderr


def test_the_mirrored_range_image_of_a_kitti_sweep_is_the_flip_of_its_range_image(boot, kitti_bins):
    """A KITTI .bin has no ring field: the mirrored sweep carries the ids `auto` found for the sweep (its
    order runs the other way once mirrored, where `auto` would fall back to geometry: on these three frames
    the same image, not on every sweep), and its range image is training's flip of the sweep's."""
    from service.range_image import RangeImageConfig, build_range_image
    from service.sensor import default_sensor_model
    from service.sweep import read_sweep

    sensor = default_sensor_model()
    for path in kitti_bins:
        sweep = read_sweep(path)
        assert sweep.ring is None
        image = build_range_image(sweep, sensor, RangeImageConfig()).image
        mirrored = build_range_image(boot.mirrored_sweep(sweep, sensor), sensor, RangeImageConfig())
        flipped = image[:, :, ::-1].copy()
        flipped[2] = -flipped[2]
        same = np.all(np.isclose(mirrored.image, flipped, atol=1e-6), axis=0)
        assert mirrored.ring_method == "field"
        assert same.mean() > 0.99  # only points on a column boundary may land in the neighbouring column


def test_the_flip_averaged_row_runs_the_first_model_on_each_image_and_its_mirror(monkeypatch, tmp_path):
    """--flip-average: rows after the variants (before --mirror's), the first model flip-averaged with its
    own post-processing and then with each variant's. Vehicles keep the model's own boxes (K = 3), so they
    score near its own row; the averaging itself is tested against a pixel-by-pixel reference in
    tests/service/test_flip.py."""
    monkeypatch.setenv("LASERNET_CACHE_DIR", str(tmp_path / "cache"))
    variants = ("--variant", "iterations=3", "--variant", "probability_threshold=0.999")
    rows = _shipped_rows(4, *variants, "--flip-average", "--mirror")
    assert list(rows) == [
        "lasernet-fp32.onnx",
        "lasernet-fp32.onnx [iterations=3]",
        "lasernet-fp32.onnx [probability_threshold=0.999]",
        "lasernet-fp32.onnx [flip-averaged]",
        "lasernet-fp32.onnx [flip-averaged] [iterations=3]",
        "lasernet-fp32.onnx [flip-averaged] [probability_threshold=0.999]",
        "lasernet-fp32.onnx [mirrored]",
    ]
    vehicle = [_vehicle_ap(cells) for cells in rows.values()]
    assert vehicle[0] > 20 and vehicle[3] > 0.8 * vehicle[0], vehicle
    # each variant post-processes the flip-averaged outputs: the model's own setting scores as its row,
    # a threshold no pixel passes scores nothing
    assert vehicle[4] == vehicle[3] and vehicle[5] == 0.0, vehicle


def test_shares_that_are_not_all_or_none_never_round_to_all_or_none(boot):
    full = np.array([[0.5], [0.6]])
    draws = np.tile(full, (1000, 1, 1)).astype(float)
    draws[:3, 1, 0] = 0.4  # below in 3 of 1000 resamples: above in 99.7 %
    assert "above in >99% |" in boot.table(["a", "b"], ["car"], full, draws).splitlines()[3]
    draws[:, 1, 0] = 0.4
    draws[:3, 1, 0] = 0.6  # above in 3 of 1000: 0.3 %
    assert "above in <1% |" in boot.table(["a", "b"], ["car"], full, draws).splitlines()[3]
    assert [boot.share(x) for x in (0.0, 1.0, 0.5, float("nan"))] == ["0%", "100%", "50%", "n/a"]
    # 10 and 1990 of the default 2000 resamples: 0.5 % was "0%"
    assert [boot.share(x) for x in (10 / 2000, 1990 / 2000, 0.0051, 0.015)] == ["<1%", ">99%", "1%", "2%"]


def test_a_class_without_any_object_is_left_out_of_the_mean_and_said_so(boot):
    full = np.array([[0.5, 0.2, np.nan], [0.6, 0.1, np.nan]])
    draws = np.tile(full, (10, 1, 1)).astype(float)
    text = boot.table(["a", "b"], ["car", "walker", "bike"], full, draws)
    rows = text.splitlines()
    assert rows[2].endswith("| 35.00 [35.00, 35.00] |")  # the mean of car and walker, not NaN
    assert "no bike in these frames: the mean is over car, walker" in text
