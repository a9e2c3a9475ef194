"""One LiDAR sweep: points in the LiDAR frame, with an optional laser id per point.

Frame (contract): x forward, y left, z up, metres. Intensity is in [0, 1] (KITTI's convention);
readers of sensors that report 0-255 divide by ``intensity_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Default upper bound on points per sweep; a 360° HDL-64E sweep has about 120k.
DEFAULT_MAX_POINTS = 300_000


@dataclass(frozen=True, eq=False)
class Sweep:
    """A validated sweep.

    Attributes:
        points: float32[N, 4] ``x, y, z, intensity`` (metres, metres, metres, [0, 1]).
        ring: int16[N] laser id per point (0-based, in the sensor's own laser numbering), or
            ``None`` when the source had no ring field; the range image then recovers it.
    """

    points: np.ndarray
    ring: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def xyz(self) -> np.ndarray:
        """float32[N, 3] positions in metres."""
        return self.points[:, :3]

    @property
    def intensity(self) -> np.ndarray:
        """float32[N] intensity in [0, 1]."""
        return self.points[:, 3]
