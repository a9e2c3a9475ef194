"""`benchmarks/train_ablation.py`'s box errors (the figures of BENCHMARKS.md's training-side ablation) against
boxes whose errors are known by construction, and a per-object loop written out as the reference."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from model_export.evaluation import EvalConfig, FrameDetections, GroundTruth
from service.boxes import box_corners
from service.reference.geometry import iou_shapely_paired
from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def ablation():
    with benchmark_script("train_ablation") as module:
        yield module


CONFIG = EvalConfig(class_names=("vehicle", "pedestrian", "bike"), difficulty=False)


def _gt(centres, sizes, headings, labels, ignored=None) -> GroundTruth:
    corners = box_corners(np.asarray(centres, float), np.asarray(sizes, float), np.asarray(headings, float))
    return GroundTruth(corners=corners, label=labels, ignored=ignored, num_points=None, difficulty=None)


def _dets(centres, sizes, headings, labels, scores) -> FrameDetections:
    corners = box_corners(np.asarray(centres, float), np.asarray(sizes, float), np.asarray(headings, float))
    return FrameDetections(
        corners=corners.reshape(-1, 4, 2), label=np.asarray(labels), score=np.asarray(scores)
    )


def test_errors_of_boxes_made_wrong_on_purpose(ablation):
    gt = _gt(
        [(20, 0), (30, 5), (40, -5), (80, 0), (20, 30), (25, 1), (50, 0)],
        [(4, 2)] * 7,
        [0.3, -1.0, 2.0, 0.0, 0.0, 0.0, 0.0],
        # (80, 0) is past 70 m, (20, 30) outside ±45°, (25, 1) a pedestrian, (50, 0) ignored (DontCare)
        [0, 0, 0, 0, 0, 1, 0],
        ignored=[False] * 6 + [True],
    )
    dets = _dets(
        # a worse-scoring exact box beside the best one, which has half the size and is turned 180° (BEV IoU
        # cannot see the turn); true size turned 10°; nothing within 1.5 m of the third object; a box on the
        # ignored object, the pedestrian and the far one
        [(20, 0), (20.5, 0), (30, 5), (43, -5), (50, 0), (25, 1), (80, 0)],
        [(4, 2), (2, 1), (4, 2), (4, 2), (1, 1), (1, 1), (1, 1)],
        [0.3, 0.3 + math.pi, -1.0 + math.radians(10), 2.0, 0.0, 0.0, 0.0],
        [0, 0, 0, 0, 0, 0, 0],
        [0.1, 0.9, 0.5, 0.5, 0.5, 0.5, 0.5],
    )
    errors = ablation.box_errors([gt], [dets], CONFIG, 0)
    assert (errors.matched, errors.objects) == (2, 3)
    assert errors.length == pytest.approx(np.median([0.5, 1.0]))
    assert errors.width == pytest.approx(np.median([0.5, 1.0]))
    assert errors.heading_pi == pytest.approx(np.median([0.0, 10.0]))
    assert errors.heading_2pi == pytest.approx(np.median([180.0, 10.0]))
    # the half-size box lies inside its 4 × 2 object (IoU 1/4); the turned one has IoU < 1
    turned = iou_shapely_paired(dets.corners[2][None], gt.corners[1][None])[0]
    assert errors.iou == pytest.approx(np.median([0.25, turned]))
    # object by object: the frame, the object's and the detection's index, the detection's rank by score
    objects = ablation.matched_objects([gt], [dets], CONFIG, 0)
    got = [(m.frame, m.obj, m.detection, m.rank) for m in objects]
    assert got == [(0, 0, 1, 1), (0, 1, 2, 2), (0, 2, -1, 0)]
    assert [m.centre for m in objects[:2]] == pytest.approx([0.5, 0.0])
    assert [m.heading for m in objects[:2]] == pytest.approx([180.0, 10.0])
    assert math.isnan(objects[2].iou) and math.isnan(objects[2].length)


def _reference(gts, dets, class_index):
    """One object at a time, with plain Python geometry."""
    ratios_l, ratios_w, errs, ious = [], [], [], []
    for gt, det in zip(gts, dets, strict=True):
        for g in range(len(gt.label)):
            if gt.label[g] != class_index or gt.ignored[g]:
                continue
            c = gt.corners[g]
            cx, cy = c.mean(axis=0)
            if math.hypot(cx, cy) > 70 or abs(math.atan2(cy, cx)) > math.pi / 4:
                continue
            best = None
            for d in range(len(det.label)):
                dc = det.corners[d]
                if det.label[d] == class_index and math.dist(dc.mean(axis=0), (cx, cy)) < 1.5:
                    if best is None or det.score[d] > det.score[best]:
                        best = d
            if best is None:
                continue
            dc = det.corners[best]

            def geometry(k):
                front = (k[0] + k[1]) / 2 - (k[2] + k[3]) / 2
                return math.hypot(*front), math.dist(k[0], k[1]), math.atan2(front[1], front[0])

            (l0, w0, h0), (l1, w1, h1) = geometry(c), geometry(dc)
            ratios_l.append(l1 / l0)
            ratios_w.append(w1 / w0)
            errs.append(math.degrees(abs(math.remainder(h1 - h0, 2 * math.pi))))
            ious.append(float(iou_shapely_paired(dc[None], c[None])[0]))
    return ratios_l, ratios_w, errs, ious


def test_random_frames_match_the_reference(ablation):
    rng = np.random.default_rng(3)
    gts, dets = [], []
    for _ in range(5):
        g = int(rng.integers(0, 12))
        centres = rng.uniform((-10, -60), (90, 60), (g, 2))
        gts.append(
            _gt(
                centres,
                rng.uniform(0.5, 6, (g, 2)),
                rng.uniform(-4, 4, g),
                rng.integers(0, 3, g),
                ignored=rng.random(g) < 0.2,
            )
        )
        d = int(rng.integers(0, 20))
        near = centres[rng.integers(0, max(g, 1), d)] if g else rng.uniform(0, 50, (d, 2))
        dets.append(
            _dets(
                near + rng.normal(0, 1.0, (d, 2)),
                rng.uniform(0.5, 6, (d, 2)),
                rng.uniform(-4, 4, d),
                rng.integers(0, 3, d),
                rng.random(d),
            )
        )
    errors = ablation.box_errors(gts, dets, CONFIG, 0)
    ratios_l, ratios_w, errs, ious = _reference(gts, dets, 0)
    assert errors.matched == len(ratios_l) > 0
    assert errors.length == pytest.approx(np.median(ratios_l))
    assert errors.width == pytest.approx(np.median(ratios_w))
    assert errors.heading_2pi == pytest.approx(np.median(errs))
    assert errors.heading_pi == pytest.approx(np.median([min(e, 180 - e) for e in errs]))
    assert errors.iou == pytest.approx(np.median(ious), abs=1e-9)


def test_no_detections_or_no_objects(ablation):
    gt = _gt([(20, 0)], [(4, 2)], [0.0], [0])
    none = FrameDetections(corners=np.zeros((0, 4, 2)), label=np.zeros(0, np.int64), score=np.zeros(0))
    errors = ablation.box_errors([gt], [none], CONFIG, 0)
    assert (errors.matched, errors.objects) == (0, 1) and math.isnan(errors.length) and math.isnan(errors.iou)
    empty = GroundTruth(
        corners=np.zeros((0, 4, 2)),
        label=np.zeros(0, np.int64),
        ignored=None,
        num_points=None,
        difficulty=None,
    )
    assert ablation.box_errors([empty], [none], CONFIG, 0).objects == 0


def test_every_variant_trains_with_the_trunk_runs_loss_unless_told_otherwise(ablation, tmp_path):
    """An ablation from a trunk compares switches, so every row must train with the loss the trunk was
    trained with (here class weights, corner symmetry and bin size, none of them --config's); an
    explicit --set and the variant's own switches still win, and --config-loss keeps --config's loss."""
    from model_export.checkpoint import save_checkpoint
    from model_export.loss import LossConfig
    from model_export.train_config import TrainConfig, config_to_dict, load_train_config
    from tests.model_fixtures import tiny_model

    trunk_loss = LossConfig(class_weights=(1.0, 1.0, 5.0, 13.0), corner_symmetry=(1, 4, 2), bin_size=0.25)
    trunk = tmp_path / "trunk.pt"
    extra = {"train_config": config_to_dict(TrainConfig(loss=trunk_loss))}
    save_checkpoint(trunk, tiny_model(), step=10, sensor=None, extra=extra)
    config = tmp_path / "config.toml"
    config.write_text("[loss]\nclass_weights = [1.0, 2.0, 2.0, 2.0]\nfocal_gamma = 1.0\n", encoding="utf-8")

    def trained_loss(loss: list[str], *flags: str, variant: str = "multimodal") -> LossConfig:
        """The loss of the run the script would start for ``variant``."""
        args = argparse.Namespace(
            config=config,
            trunk=trunk,
            steps=1,
            out=tmp_path / "runs",
            overrides=list(flags),
            loss=loss,
            lasers=64,
        )
        chosen = next(v for v in ablation.VARIANTS if v.name == variant)
        command = ablation._train_command(args, chosen, threads=1)
        return load_train_config(config, [command[i + 1] for i, w in enumerate(command) if w == "--set"]).loss

    inherited = ablation.loss_overrides_of(trunk)
    assert trained_loss(inherited) == trunk_loss  # focal_gamma too: the trunk's 2.0, not the file's 1.0
    assert trained_loss(inherited, "loss.class_weights=[1, 1, 1, 1]").class_weights == (1, 1, 1, 1)
    no_ms = trained_loss(inherited, variant="unimodal-no-ms")  # the variant's switch over the trunk's loss
    assert (no_ms.mean_shift, no_ms.bin_size) == (False, 0.25)
    assert trained_loss(inherited, variant="mean-only").corner_symmetry == (1, 4, 2)
    own = trained_loss([])  # --config-loss
    assert (own.class_weights, own.focal_gamma, own.corner_symmetry) == ((1.0, 2.0, 2.0, 2.0), 1.0, None)

    # every variant's rows, whatever the config's: one per laser, or the sensor's laser count uniform (a
    # config of 32 uniform rows made every row uniform, the table still saying "laser")
    def trained_rows(variant: str) -> int | None:
        args = argparse.Namespace(
            config=config, trunk=None, steps=1, out=tmp_path / "rows", overrides=[], loss=[], lasers=64
        )
        chosen = next(v for v in ablation.VARIANTS if v.name == variant)
        command = ablation._train_command(args, chosen, threads=1)
        sets = [command[i + 1] for i, w in enumerate(command) if w == "--set"]
        return load_train_config(config, ["data.rows=32", *sets]).data.rows

    assert trained_rows("unimodal-uniform") == 64
    assert {trained_rows(v.name) for v in ablation.VARIANTS if v.spacing == "laser"} == {None}

    bare = tmp_path / "bare.pt"
    save_checkpoint(bare, tiny_model(), step=10, sensor=None)
    assert ablation.loss_overrides_of(bare) == []

    # a run already there resumes with its own loss (one made with --config's loss, before the trunk's
    # was the default, must not be refused on resume for a loss that changed under it)
    made = tmp_path / "runs" / "multimodal"
    made.mkdir(parents=True)
    run_loss = LossConfig(class_weights=(1.0, 2.0, 2.0, 2.0), focal_gamma=1.0)
    extra = {"train_config": config_to_dict(TrainConfig(loss=run_loss))}
    save_checkpoint(made / "last.pt", tiny_model(), step=10, sensor=None, extra=extra)
    assert trained_loss(inherited) == run_loss


def test_the_documented_command_with_a_frozen_trunk_gets_past_its_config(ablation, monkeypatch, tmp_path):
    """BENCHMARKS.md's command (--trunk with --set freeze_trunk=true) read the shared config without the
    trunk each variant gets, and stopped at once with freeze_trunk's ConfigError traceback."""
    from model_export.checkpoint import save_checkpoint
    from tests.model_fixtures import tiny_model

    trunk = tmp_path / "trunk.pt"
    save_checkpoint(trunk, tiny_model(), step=10, sensor=None)

    class Reached(Exception):
        pass

    def reached(*args, **kwargs):
        raise Reached

    monkeypatch.setattr(ablation, "labelled_dataset", reached)  # the step after the config's
    argv = ["--trunk", str(trunk), "--steps", "1", "--out", str(tmp_path / "runs")]
    with pytest.raises(Reached):
        ablation.main([*argv, "--set", "freeze_trunk=true", "--set", "precision=fp32"])
    with pytest.raises(SystemExit) as info:  # a config error is a usage error, not a traceback
        ablation.main([*argv, "--set", "data.turns=2"])
    assert info.value.code == 2
