"""Random evaluation frames (ground truth and detections) for the tests that compare a script's counts with
``lasernet evaluate``'s."""

from __future__ import annotations

import math

import numpy as np

from model_export.evaluation import FrameDetections, GroundTruth
from service.boxes import box_corners


def random_eval_frame(
    rng: np.random.Generator, ignored_share: float = 0.2, score_decimals: int | None = None
) -> tuple[GroundTruth, FrameDetections]:
    """Up to 7 objects of the three classes in the front 70 m (some ignored, some of no class), two
    detections jittered around each object and five anywhere, with random labels and scores in [0, 1)
    (rounded to ``score_decimals`` when given, so that scores tie)."""
    g = int(rng.integers(0, 8))
    label = rng.integers(0, 3, g)
    sizes = np.array([[4.0, 1.8], [0.8, 0.6], [1.8, 0.6]])[label]
    centres = np.column_stack([rng.uniform(2, 75, g), rng.uniform(-40, 40, g)])
    headings = rng.uniform(-math.pi, math.pi, g)
    ignored = rng.random(g) < ignored_share
    label = np.where(ignored & (rng.random(g) < 0.5), -1, label)
    gt = GroundTruth(
        corners=box_corners(centres, sizes, headings).reshape(-1, 4, 2),
        label=label,
        ignored=ignored,
        num_points=rng.integers(0, 3, g) * 10,
        difficulty=None,
    )
    # detections jittered around the objects, and some anywhere
    near = rng.integers(0, max(g, 1), 2 * g) if g else np.zeros(0, np.int64)
    d_centres = np.concatenate(
        [centres[near] + rng.normal(0, 0.3, (near.size, 2)), rng.uniform(-10, 75, (5, 2))]
    )
    d_sizes = np.concatenate([sizes[near] * rng.uniform(0.8, 1.2, (near.size, 2)), np.full((5, 2), 2.0)])
    d_headings = np.concatenate([headings[near] + rng.normal(0, 0.2, near.size), rng.uniform(-3, 3, 5)])
    d = d_centres.shape[0]
    score = rng.random(d)
    if score_decimals is not None:
        score = np.round(score, score_decimals)
    det = FrameDetections(
        corners=box_corners(d_centres, d_sizes, d_headings).reshape(-1, 4, 2),
        label=rng.integers(0, 3, d),
        score=score,
    )
    return gt, det
