"""Per-pixel training targets from ground-truth boxes (paper §3.5), numpy; collated to torch for the loss.

Every valid pixel (mask = 1) gets the object it lies in: the point's (x, y, z) is recomputed from the
range image's own channels exactly as the network does (ρ = √max(r² − z², 0), x = ρ cos θ,
y = ρ sin θ, z = height), and :func:`model_export.data.kitti.points_in_boxes` finds the first box
containing it (faces count as inside). Then:

- a pixel in a box of a known class c gets label 1 + c, that box's index and its BEV corners;
- a pixel in a box of an ignored type (class −1: KITTI Tram, Misc, …) is ignored;
- a pixel in no box is background (label 0), unless ``ignore_points`` marks it (a DontCare region), in
  which case it is ignored; a DontCare region never overrides a labelled object's pixel;
- invalid pixels (no point) have label 0, object −1 and are neither used nor "ignored".

The loss uses valid, non-ignored pixels for classification and the object pixels for regression.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from model_export.data.kitti import KittiFrame, points_in_boxes
from service.boxes import box_corners

__all__ = [
    "BatchTargets",
    "Targets",
    "build_targets",
    "collate_targets",
    "range_image_xyz",
    "targets_from_frame",
]


@dataclass(frozen=True, eq=False)
class Targets:
    """One image's targets (H × W the range image's size).

    labels: int64[H, W], 0 background, 1 + c for class c (the channel of ``class_probs``).
    object_index: int64[H, W], index of the pixel's box in the frame's box list, −1 for none/ignored.
    corners: float32[8, H, W] metres, the flat BEV corners ``[b1x, b1y, …, b4x, b4y]`` (service.boxes
        order) of the pixel's box; 0 where object_index is −1.
    valid: bool[H, W], the range image's mask.
    ignore: bool[H, W], valid pixels excluded from every loss term.
    """

    labels: np.ndarray
    object_index: np.ndarray
    corners: np.ndarray
    valid: np.ndarray
    ignore: np.ndarray

    @property
    def num_objects(self) -> int:
        """Objects with at least one pixel."""
        return int(np.unique(self.object_index[self.object_index >= 0]).size)


def range_image_xyz(image: npt.ArrayLike) -> np.ndarray:
    """float64[H, W, 3] points (x, y, z) metres of a raw range image float[5, H, W] (0 where empty)."""
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 3 or image.shape[0] != 5:
        raise ValueError(f"image must have shape [5, H, W], got {list(image.shape)}")
    r, z, theta, mask = image[0], image[1], image[2], image[4] > 0
    rho = np.sqrt(np.maximum(r * r - z * z, 0.0))
    xyz = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=-1)
    return np.where(mask[..., None], xyz, 0.0)


def build_targets(
    image: npt.ArrayLike,
    boxes: npt.ArrayLike,
    classes: npt.ArrayLike,
    ignore_points: np.ndarray | None = None,
) -> Targets:
    """Targets of one raw range image (module docstring for the rules).

    image: float[5, H, W] raw channels; boxes: float[M, 7] (x, y, z, l, w, h, heading) LiDAR frame
    metres/radians (M may be 0); classes: int[M], class index per box or −1 for an ignored type;
    ignore_points: optional bool[H, W], pixels in ignore (DontCare) regions.
    """
    image = np.asarray(image)
    xyz = range_image_xyz(image)
    h, w = xyz.shape[:2]
    rows = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    cls = np.asarray(classes, dtype=np.int64).reshape(-1)
    if cls.shape[0] != rows.shape[0]:
        raise ValueError(f"classes must have one entry per box ({rows.shape[0]}), got {cls.shape[0]}")
    if cls.size and (cls.min() < -1):
        raise ValueError("classes must be ≥ −1 (−1 = ignored type)")
    valid = image[4] > 0
    if ignore_points is not None and np.shape(ignore_points) != (h, w):
        raise ValueError(f"ignore_points must have shape {(h, w)}, got {np.shape(ignore_points)}")

    flat_valid = valid.reshape(-1)
    box_of_point = np.full(h * w, -1, dtype=np.int64)
    box_of_point[flat_valid] = points_in_boxes(xyz.reshape(-1, 3)[flat_valid], rows)
    box_of_point = box_of_point.reshape(h, w)
    in_box = box_of_point >= 0
    box_class = np.where(in_box, cls[np.maximum(box_of_point, 0)] if cls.size else -1, -1)
    on_object = in_box & (box_class >= 0)
    ignore = valid & in_box & (box_class < 0)
    if ignore_points is not None:
        ignore |= valid & ~in_box & np.asarray(ignore_points, dtype=bool)

    labels = np.where(on_object, box_class + 1, 0).astype(np.int64)
    object_index = np.where(on_object, box_of_point, -1).astype(np.int64)
    corners = np.zeros((8, h, w), dtype=np.float32)
    if rows.shape[0]:
        bev = box_corners(rows[:, :2], rows[:, 3:5], rows[:, 6]).reshape(-1, 8)  # [M, 8]
        corners[:, on_object] = bev[object_index[on_object]].T
    return Targets(labels=labels, object_index=object_index, corners=corners, valid=valid, ignore=ignore)


def targets_from_frame(image: npt.ArrayLike, frame: KittiFrame, class_names: Sequence[str]) -> Targets:
    """:func:`build_targets` for a KITTI frame: its objects' boxes and classes, its ignore regions.

    Objects whose class is None (ignored KITTI types) or not in ``class_names`` are ignored types. The
    ignore regions are the DontCare boxes and, for a frame labelled only in camera 2's view (real KITTI:
    the camera sees about ±41°, the front image spans ±45°), all beyond the camera's left and right
    edges (``IgnoreRegions.outside_view``): a point there outside every box is ignored, not background,
    as an object there has no label.
    """
    names = list(class_names)
    classes = [names.index(obj.cls) if obj.cls in names else -1 for obj in frame.objects]
    xyz = range_image_xyz(image)
    h, w = xyz.shape[:2]
    ignore = frame.ignore.contains_points(xyz.reshape(-1, 3)).reshape(h, w) & (np.asarray(image)[4] > 0)
    return build_targets(image, frame.boxes(), np.array(classes, dtype=np.int64), ignore)


@dataclass(frozen=True, eq=False)
class BatchTargets:
    """:class:`Targets` of B images stacked into torch tensors ([B, H, W] / [B, 8, H, W])."""

    labels: torch.Tensor
    object_index: torch.Tensor
    corners: torch.Tensor
    valid: torch.Tensor
    ignore: torch.Tensor

    def to(self, device: torch.device | str) -> BatchTargets:
        return BatchTargets(
            *(t.to(device) for t in (self.labels, self.object_index, self.corners, self.valid, self.ignore))
        )


def collate_targets(items: Sequence[Targets]) -> BatchTargets:
    """Stack per-image targets (all of one H × W) into a :class:`BatchTargets`."""
    if not items:
        raise ValueError("collate_targets needs at least one Targets")
    return BatchTargets(
        labels=torch.from_numpy(np.stack([t.labels for t in items])),
        object_index=torch.from_numpy(np.stack([t.object_index for t in items])),
        corners=torch.from_numpy(np.stack([t.corners for t in items])),
        valid=torch.from_numpy(np.stack([t.valid for t in items])),
        ignore=torch.from_numpy(np.stack([t.ignore for t in items])),
    )
