"""Config overrides for a training run small enough for a test: an 8-channel network on 16 × 64 images."""

from __future__ import annotations

TINY_TRAINING = [
    "network.channels=[8, 8, 8]",
    "network.extraction_blocks=1",
    "network.aggregation_blocks=1",
    "data.columns=64",
    "data.rows=16",
    "threads=1",
    "log_every=1",
]
