"""The KITTI layout reader/writer: label lines, calibration, box conversion, points in boxes, frames.

Numeric results are compared with slow references written here from KITTI's devkit definitions
(homogeneous matrices multiplied by hand, the devkit's corner construction, per-point loops), and
on the real frames with facts that do not come from this code: the LiDAR points, the annotators'
2D boxes, and the project's CSV of converted labels.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model_export.data.kitti import (
    CLASS_NAMES,
    KITTI_CLASS_MAP,
    NO_BBOX,
    Box3D,
    Calibration,
    DatasetError,
    Difficulty,
    IgnoreRegions,
    KittiDataset,
    LabelFormatError,
    LabelObject,
    box_to_label,
    boxes_to_array,
    count_points_in_boxes,
    difficulty,
    format_label_line,
    kitti_class,
    label_to_box,
    parse_label_line,
    points_in_boxes,
    read_calib,
    read_label_file,
    write_calib,
    write_frame,
    write_label_file,
)
from service.boxes import box_corners
from service.sweep import Sweep

# ------------------------------------------------------------------------------------------------
# References written from the KITTI devkit's definitions


def ref_velo_to_rect(calib: Calibration, xyz: np.ndarray) -> np.ndarray:
    """x_rect = R0_rect · Tr_velo_to_cam · [x; 1], one point at a time with 4×4 matrices."""
    r0 = np.eye(4)
    r0[:3, :3] = calib.R0_rect
    tr = np.eye(4)
    tr[:3, :] = calib.Tr_velo_to_cam
    m = r0 @ tr
    return np.array([(m @ np.append(p, 1.0))[:3] for p in xyz]).reshape(-1, 3)


def ref_project(calib: Calibration, xyz_velo: np.ndarray) -> np.ndarray:
    """Pixels of LiDAR points, P2 · R0_rect · Tr_velo_to_cam · [x; 1], dehomogenised."""
    rect = ref_velo_to_rect(calib, xyz_velo)
    out = []
    for p in rect:
        h = calib.P2 @ np.append(p, 1.0)
        out.append(h[:2] / h[2])
    return np.array(out).reshape(-1, 2)


def devkit_corners_rect(obj: LabelObject) -> np.ndarray:
    """[8, 3] corners of a label's box in the rect camera frame, as the devkit's computeBox3D."""
    l, w, h = obj.l, obj.w, obj.h  # noqa: E741
    x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
    y = [0, 0, 0, 0, -h, -h, -h, -h]
    z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    c, s = math.cos(obj.rotation_y), math.sin(obj.rotation_y)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return (rot @ np.array([x, y, z])).T + obj.location


def ref_inside(point: np.ndarray, row: np.ndarray) -> bool:
    x, y, z, length, width, height, heading = (float(v) for v in row)
    dx, dy = float(point[0]) - x, float(point[1]) - y
    along = math.cos(heading) * dx + math.sin(heading) * dy
    across = -math.sin(heading) * dx + math.cos(heading) * dy
    return abs(along) <= length / 2 and abs(across) <= width / 2 and abs(float(point[2]) - z) <= height / 2


def bbox_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / area


def near_identity_rotation(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A rotation a few times ``scale`` radians from the identity (the nearest one to I + noise)."""
    u, _, vt = np.linalg.svd(np.eye(3) + scale * rng.normal(size=(3, 3)))
    return u @ vt


def random_calibration(rng: np.random.Generator) -> Calibration:
    """A camera looking along the LiDAR's +x (like KITTI's), perturbed by a few degrees."""
    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tr = np.hstack([near_identity_rotation(rng, 0.05) @ base, rng.normal(scale=0.3, size=(3, 1))])
    r0 = near_identity_rotation(rng, 0.01)
    f = rng.uniform(650, 750)
    p2 = np.array(
        [[f, 0, rng.uniform(590, 620), 45.0], [0, f, rng.uniform(170, 185), -0.3], [0, 0, 1, 0.005]]
    )
    return Calibration(P2=p2, R0_rect=r0, Tr_velo_to_cam=tr, image_size=(1242, 375))


def random_box(rng: np.random.Generator, x_range: tuple[float, float] = (5.0, 60.0)) -> Box3D:
    return Box3D(
        center=np.array([rng.uniform(*x_range), rng.uniform(-20, 20), rng.uniform(-2, 0)]),
        size=rng.uniform([0.5, 0.4, 1.0], [12.0, 3.0, 3.5]),
        heading=rng.uniform(-math.pi, math.pi),
    )


def random_label(rng: np.random.Generator, *, score: bool) -> LabelObject:
    r = lambda lo, hi: round(float(rng.uniform(lo, hi)), 2)  # noqa: E731
    x1, y1 = r(0, 1000), r(0, 300)
    return LabelObject(
        type=str(rng.choice(["Car", "Van", "Pedestrian", "Cyclist", "Tram", "Misc"])),
        truncated=r(0, 1),
        occluded=int(rng.integers(0, 4)),
        alpha=r(-math.pi, math.pi),
        bbox=np.array([x1, y1, x1 + r(1, 200), y1 + r(1, 70)]),
        h=r(1, 4),
        w=r(0.4, 3),
        l=r(0.5, 12),
        location=np.array([r(-30, 30), r(-1, 3), r(1, 80)]),
        rotation_y=r(-math.pi, math.pi),
        score=float(rng.uniform(0, 20)) if score else None,
    )


def assert_label_close(a: LabelObject, b: LabelObject, tol: float) -> None:
    assert a.type == b.type and a.occluded == b.occluded
    for name in ("truncated", "alpha", "h", "w", "l", "rotation_y"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), abs=tol), name
    np.testing.assert_allclose(a.bbox, b.bbox, atol=tol)
    np.testing.assert_allclose(a.location, b.location, atol=tol)


# ------------------------------------------------------------------------------------------------
# Label lines


def test_label_line_round_trip_on_random_objects(rng: np.random.Generator) -> None:
    for i in range(200):
        obj = random_label(rng, score=i % 2 == 0)
        line = format_label_line(obj)
        back = parse_label_line(line)
        assert_label_close(back, obj, 1e-9)
        if obj.score is None:
            assert back.score is None and len(line.split()) == 15
        else:
            # 9 digits: two scores 1e-7 apart (relative, float32's resolution) keep their order in the file
            assert back.score == pytest.approx(obj.score, rel=1e-8)
            close = dataclasses.replace(obj, score=obj.score * (1 + 1e-7))
            assert parse_label_line(format_label_line(close)).score > back.score
        assert format_label_line(back) == line


def test_label_line_rounds_to_two_decimals() -> None:
    obj = LabelObject(
        "Car", 0.123, 1, 0.456, [1.234, 2.345, 3.456, 4.567], 1.5, 1.6, 3.9, [1.111, 2.0, 30.0], 0.5
    )
    fields = format_label_line(obj).split()
    assert fields[:5] == ["Car", "0.12", "1", "0.46", "1.23"]
    assert fields[11] == "1.11"


def test_dontcare_is_written_as_the_official_files() -> None:
    line = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
    obj = parse_label_line(line)
    assert obj.is_dontcare and obj.occluded == -1 and obj.location.tolist() == [-1000.0] * 3
    assert format_label_line(obj) == line


def test_label_file_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    objects = [random_label(rng, score=False) for _ in range(7)]
    path = tmp_path / "000007.txt"
    write_label_file(path, objects)
    back = read_label_file(path)
    assert len(back) == len(objects)
    for a, b in zip(back, objects, strict=True):
        assert_label_close(a, b, 1e-9)
    write_label_file(path, [])
    assert path.read_text() == "" and read_label_file(path) == []


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2", "expected 15 fields"),
        ("Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1 0.9 7", "got 17"),
        ("Car 0.00 0 abc 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1", "alpha is not a number: 'abc'"),
        ("Car 0.00 0 1.0 1 2 3 4 nan 1.6 3.9 1 2 30 0.1", "h must be finite"),
        ("Car 0.00 1.5 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1", "occluded must be an integer"),
        ("", "got 0"),
    ],
)
def test_malformed_label_lines_are_rejected_clearly(line: str, message: str) -> None:
    with pytest.raises(LabelFormatError, match=message):
        parse_label_line(line)


def test_malformed_label_file_names_the_path_and_line(tmp_path: Path) -> None:
    path = tmp_path / "label.txt"
    path.write_text(
        "Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1\n\nCar 0.00 0 1.0 1 2 3 x 1.5 1.6 3.9 1 2 30 0.1\n"
    )
    with pytest.raises(LabelFormatError, match=r"label\.txt: line 3: y2 is not a number"):
        read_label_file(path)
    with pytest.raises(DatasetError, match=r"missing\.txt: label file not found"):
        read_label_file(tmp_path / "missing.txt")


def test_label_types_are_read_in_any_case_and_unknown_ones_refused(tmp_path: Path) -> None:
    """The devkit compares types ignoring case: `car` lines were ignored as an unknown type (no vehicle in
    the ground truth, AP "—") and a `dontcare` line failed on its -1 size; a `Bus` was silently unscored."""
    path = tmp_path / "label.txt"
    dontcare = "-1 -1 -10 10 20 30 40 -1 -1 -1 -1000 -1000 -1000 -10"
    path.write_text(
        f"car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1\ndontcare {dontcare}\n"
        "PERSON_SITTING 0 0 0 1 2 3 4 1 1 1 1 2 30 0\n"
    )
    objects = read_label_file(path)
    assert [obj.type for obj in objects] == ["Car", "DontCare", "Person_sitting"]
    assert objects[1].is_dontcare and kitti_class(objects[0].type) == "vehicle"
    path.write_text(
        "Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1\nBus 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 30 0.1\n"
    )
    with pytest.raises(LabelFormatError, match=r"label\.txt: line 2: type 'Bus' is not one of KITTI's"):
        read_label_file(path)


def test_label_object_rejects_bad_values() -> None:
    good = dict(
        type="Car", truncated=0, occluded=0, alpha=0, bbox=[0, 0, 1, 1], h=1, w=1, l=1, location=[0, 0, 5]
    )
    LabelObject(**good, rotation_y=0)
    for change, message in [
        ({"type": "Big Car"}, "without whitespace"),
        ({"bbox": [0, 0, 1]}, "bbox must have shape"),
        ({"occluded": 0.5}, "occluded must be an integer"),
    ]:
        with pytest.raises(ValueError, match=message):
            LabelObject(**{**good, **change}, rotation_y=0)


# ------------------------------------------------------------------------------------------------
# Calibration


def test_calib_write_read_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    for calib in (Calibration.canonical(), random_calibration(rng)):
        path = tmp_path / "calib.txt"
        write_calib(path, calib)
        back = read_calib(path, image_size=calib.image_size)
        for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
            np.testing.assert_allclose(getattr(back, name), getattr(calib, name), rtol=1e-12, atol=1e-15)
        keys = [line.split(":")[0] for line in path.read_text().splitlines() if line]
        assert keys == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
    # Unknown projections are written as P2 and an unknown IMU transform as the identity.
    bare = random_calibration(rng)
    write_calib(tmp_path / "bare.txt", bare)
    back = read_calib(tmp_path / "bare.txt")
    np.testing.assert_allclose(back.P0, bare.P2, rtol=1e-12)
    np.testing.assert_allclose(back.P3, bare.P2, rtol=1e-12)
    np.testing.assert_array_equal(back.Tr_imu_to_velo, np.hstack([np.eye(3), np.zeros((3, 1))]))


def test_calib_reads_the_tracking_benchmark_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    # The tracking benchmark's calib files write R_rect, Tr_velo_cam and Tr_imu_velo without a colon.
    calib = random_calibration(rng)
    write_calib(tmp_path / "object.txt", calib)
    lines = []
    for line in (tmp_path / "object.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        tracking = {"R0_rect": "R_rect", "Tr_velo_to_cam": "Tr_velo_cam", "Tr_imu_to_velo": "Tr_imu_velo"}
        lines.append(f"{tracking[key]}{rest}" if key in tracking else line)
    path = tmp_path / "tracking.txt"
    path.write_text("\n".join(lines) + "\n")
    assert "R_rect " in path.read_text() and "R_rect:" not in path.read_text()
    back = read_calib(path, image_size=calib.image_size)
    for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
        np.testing.assert_allclose(getattr(back, name), getattr(calib, name), rtol=1e-12, atol=1e-15)


def test_label_and_calib_files_saved_with_a_byte_order_mark_read_the_same(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    calib = random_calibration(rng)
    write_calib(tmp_path / "calib.txt", calib)
    (tmp_path / "bom.txt").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "calib.txt").read_bytes())
    np.testing.assert_array_equal(read_calib(tmp_path / "bom.txt").P0, read_calib(tmp_path / "calib.txt").P0)
    line = "Truck 0.00 0 -1.57 599.41 156.40 629.75 189.25 2.85 2.63 12.34 0.47 1.49 69.44 -1.56\n"
    (tmp_path / "label.txt").write_bytes(b"\xef\xbb\xbf" + line.encode())
    assert [obj.type for obj in read_label_file(tmp_path / "label.txt")] == ["Truck"]


def test_calib_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"nope\.txt: calibration file not found"):
        read_calib(tmp_path / "nope.txt")
    path = tmp_path / "bad.txt"
    path.write_text("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"bad\.txt:1: P2 needs 12 finite numbers, got 3"):
        read_calib(path)
    path.write_text("R0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(DatasetError, match="lacks P2, Tr_velo_to_cam"):
        read_calib(path)
    path.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(DatasetError, match="not a number"):
        read_calib(path)


def test_transforms_match_the_reference_and_invert(rng: np.random.Generator) -> None:
    xyz = rng.uniform(-50, 50, size=(300, 3))
    for calib in (Calibration.canonical(), random_calibration(rng)):
        rect = calib.velo_to_rect(xyz)
        np.testing.assert_allclose(rect, ref_velo_to_rect(calib, xyz), atol=1e-9)
        np.testing.assert_allclose(calib.rect_to_velo(rect), xyz, atol=1e-9)
        np.testing.assert_allclose(calib.velo_to_rect(calib.rect_to_velo(xyz)), xyz, atol=1e-9)
        assert calib.velo_to_rect(np.zeros((0, 3))).shape == (0, 3)
        uv, depth = calib.project_velo(xyz)
        front = depth > 0
        assert 0 < front.sum() < len(xyz)
        np.testing.assert_allclose(uv[front], ref_project(calib, xyz[front]), rtol=1e-9)
        assert np.isnan(uv[~front]).all()
        with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
            calib.velo_to_rect(np.zeros((4, 2)))


def test_in_view_is_the_projection_between_the_image_s_left_and_right_edges(rng: np.random.Generator) -> None:
    for calib in (Calibration.canonical(), random_calibration(rng)):
        xyz = rng.uniform([-30, -60, -5], [80, 60, 5], size=(2000, 3))
        got = calib.in_view(xyz)
        rect = ref_velo_to_rect(calib, xyz)
        width = calib.image_size[0]
        for point, rect_point, seen in zip(xyz, rect, got, strict=True):
            h = calib.P2 @ np.append(rect_point, 1.0)
            expected = h[2] > 0 and 0 <= h[0] / h[2] < width
            assert seen == expected, point
        assert 0 < got.sum() < len(xyz)
        assert calib.in_view(np.zeros((0, 3))).shape == (0,)


def test_calibration_rejects_bad_matrices() -> None:
    canonical = Calibration.canonical()
    with pytest.raises(ValueError, match="P2 must have shape"):
        Calibration(P2=np.eye(3), R0_rect=canonical.R0_rect, Tr_velo_to_cam=canonical.Tr_velo_to_cam)
    with pytest.raises(ValueError, match="singular"):
        Calibration(P2=canonical.P2, R0_rect=np.zeros((3, 3)), Tr_velo_to_cam=canonical.Tr_velo_to_cam)
    with pytest.raises(ValueError, match="image_size"):
        Calibration(canonical.P2, canonical.R0_rect, canonical.Tr_velo_to_cam, image_size=(0, 375))


# ------------------------------------------------------------------------------------------------
# Boxes


def test_box3d_corners() -> None:
    box = Box3D(center=[10.0, 2.0, -1.0], size=[4.0, 2.0, 1.5], heading=0.3)
    np.testing.assert_allclose(box.corners_bev(), box_corners([10.0, 2.0], [4.0, 2.0], 0.3))
    corners = box.corners_3d()
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners[:4, :2], box.corners_bev())
    np.testing.assert_allclose(corners[4:, :2], box.corners_bev())
    np.testing.assert_allclose(corners[:, 2], [-1.75] * 4 + [-0.25] * 4)
    assert box.bottom_z == pytest.approx(-1.75) and box.top_z == pytest.approx(-0.25)
    assert Box3D(center=[0, 0, 0], size=[1, 1, 1], heading=3 * math.pi).heading == pytest.approx(math.pi)
    assert Box3D.from_array(box.to_array()).to_array().tolist() == box.to_array().tolist()
    assert boxes_to_array([]).shape == (0, 7)
    with pytest.raises(ValueError, match="non-negative"):
        Box3D(center=[0, 0, 0], size=[1, -1, 1], heading=0.0)


def test_box_label_round_trip_on_random_boxes(rng: np.random.Generator) -> None:
    calib = Calibration.canonical()
    for _ in range(200):
        box = random_box(rng, x_range=(-60.0, 60.0))
        label = box_to_label(box, "Car", calib)
        back = label_to_box(label, calib)
        np.testing.assert_allclose(back.center, box.center, atol=1e-9)
        np.testing.assert_allclose(back.size, box.size, atol=1e-12)
        assert math.remainder(back.heading - box.heading, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        x, _, z = label.location
        assert math.remainder(
            label.alpha - label.rotation_y + math.atan2(x, z), 2 * math.pi
        ) == pytest.approx(0.0, abs=1e-9)
        assert -math.pi < label.rotation_y <= math.pi and -math.pi < label.alpha <= math.pi
        # Through a file (two decimals) the box moves by at most the rounding.
        reread = label_to_box(parse_label_line(format_label_line(label)), calib)
        np.testing.assert_allclose(reread.center, box.center, atol=0.02)


def test_label_to_box_matches_the_devkit_corners(rng: np.random.Generator) -> None:
    """Our LiDAR box's corners are the devkit's rect-frame corners mapped to the LiDAR frame, up to
    the half-degree tilt between the camera's and the LiDAR's vertical (millimetres)."""
    for calib in (Calibration.canonical(), random_calibration(rng)):
        r0 = np.block([[calib.R0_rect, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
        inverse = np.linalg.inv(r0 @ np.vstack([calib.Tr_velo_to_cam, [0, 0, 0, 1]]))
        for _ in range(50):
            label = random_label(rng, score=False)
            devkit = (inverse[:3, :3] @ devkit_corners_rect(label).T).T + inverse[:3, 3]
            ours = label_to_box(label, calib).corners_3d()
            distance = np.linalg.norm(devkit[:, None, :] - ours[None, :, :], axis=-1)
            # Same corners, and the same pairing (bottom/top, front/back, left/right).
            tilt_allowance = 0.05 * max(label.l, label.w, label.h) + 1e-6
            assert distance.min(axis=1).max() < tilt_allowance
            assert len(set(distance.argmin(axis=1).tolist())) == 8


def test_heading_is_close_to_the_ideal_calibration_formula() -> None:
    calib = Calibration.canonical()
    ry = np.linspace(-math.pi, math.pi, 37)
    heading = calib.rotation_y_to_heading(ry)
    ideal = -ry - math.pi / 2
    assert np.abs(np.vectorize(math.remainder)(heading - ideal, 2 * math.pi)).max() < 0.02
    np.testing.assert_allclose(np.cos(calib.heading_to_rotation_y(heading) - ry), 1.0, atol=1e-12)


def test_box_to_label_bbox_is_the_projected_corners(rng: np.random.Generator) -> None:
    calib = Calibration.canonical()
    width, height = calib.image_size
    checked = 0
    for _ in range(200):
        box = random_box(rng)
        bbox = box_to_label(box, "Car", calib).bbox
        corners = box.corners_3d()
        if np.any(ref_velo_to_rect(calib, corners)[:, 2] <= 0.1):
            continue
        uv = ref_project(calib, corners)
        expected = np.concatenate(
            [
                np.clip(uv.min(axis=0), 0, [width - 1, height - 1]),
                np.clip(uv.max(axis=0), 0, [width - 1, height - 1]),
            ]
        )
        if expected[2] <= expected[0] or expected[3] <= expected[1]:
            assert tuple(bbox) == NO_BBOX
        else:
            np.testing.assert_allclose(bbox, expected, atol=1e-6)
            checked += 1
    assert checked > 50


def test_box_to_label_behind_and_beside_the_camera() -> None:
    calib = Calibration.canonical()
    width, height = calib.image_size
    behind = box_to_label(Box3D(center=[-10.0, 0.0, -1.0], size=[4, 2, 1.5], heading=0.0), "Car", calib)
    assert tuple(behind.bbox) == NO_BBOX and difficulty(behind) is None
    outside = box_to_label(Box3D(center=[2.0, 30.0, -1.0], size=[4, 2, 1.5], heading=0.0), "Car", calib)
    assert tuple(outside.bbox) == NO_BBOX
    # Straddling the camera plane straight ahead, below the camera: the visible part runs off the
    # image's left, right and bottom edges; its far top edge (≈ 0.3 m below the camera, 2.5 m
    # ahead) is below the horizon row (≈ 180).
    straddle = box_to_label(Box3D(center=[0.5, 0.0, -1.0], size=[4, 2, 1.5], heading=0.0), "Car", calib)
    x1, y1, x2, y2 = straddle.bbox
    assert (x1, x2, y2) == (0.0, width - 1, height - 1)
    assert 180 < y1 < height - 1


def test_label_to_box_refuses_dontcare() -> None:
    line = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
    with pytest.raises(ValueError, match="DontCare"):
        label_to_box(parse_label_line(line), Calibration.canonical())


# ------------------------------------------------------------------------------------------------
# Classes and difficulty


def test_class_map() -> None:
    assert CLASS_NAMES == ("vehicle", "pedestrian", "bike")
    assert set(KITTI_CLASS_MAP.values()) == set(CLASS_NAMES)
    assert KITTI_CLASS_MAP["Van"] == "vehicle" and KITTI_CLASS_MAP["Person_sitting"] == "pedestrian"
    assert (
        "Tram" not in KITTI_CLASS_MAP and "Misc" not in KITTI_CLASS_MAP and "DontCare" not in KITTI_CLASS_MAP
    )


@pytest.mark.parametrize(
    ("height", "occluded", "truncated", "expected"),
    [
        (40.01, 0, 0.15, Difficulty.EASY),
        # the devkit ignores a box of exactly the level's height (height <= MIN_HEIGHT)
        (40.0, 0, 0.0, Difficulty.MODERATE),
        (39.99, 0, 0.0, Difficulty.MODERATE),
        (40.01, 1, 0.0, Difficulty.MODERATE),
        (40.01, 0, 0.16, Difficulty.MODERATE),
        (25.01, 1, 0.30, Difficulty.MODERATE),
        (25.0, 1, 0.30, None),
        (25.01, 2, 0.0, Difficulty.HARD),
        (30.0, 0, 0.31, Difficulty.HARD),
        (25.01, 2, 0.50, Difficulty.HARD),
        (24.99, 0, 0.0, None),
        (100.0, 3, 0.0, None),
        (100.0, 0, 0.51, None),
    ],
)
def test_difficulty(height: float, occluded: int, truncated: float, expected: Difficulty | None) -> None:
    obj = LabelObject(
        "Car", truncated, occluded, 0.0, [10, 100, 50, 100 + height], 1.5, 1.6, 4, [0, 1.6, 20], 0
    )
    assert difficulty(obj) is expected


def test_dontcare_has_no_difficulty() -> None:
    line = "DontCare -1 -1 -10 503.89 100.00 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
    assert difficulty(parse_label_line(line)) is None


# ------------------------------------------------------------------------------------------------
# Points in boxes


def test_points_in_boxes_matches_the_reference(rng: np.random.Generator) -> None:
    rows = np.array(
        [random_box(rng, x_range=(-5.0, 5.0)).to_array() for _ in range(12)]
    )  # dense: many overlaps
    rows[:, :2] *= 0.5
    xyz = rng.uniform([-12, -12, -4], [12, 12, 2], size=(3000, 3))
    index = points_in_boxes(xyz, rows)
    counts = count_points_in_boxes(xyz, rows)
    assert index.dtype == np.int64 and counts.dtype == np.int64
    ref_index = np.full(len(xyz), -1)
    ref_counts = np.zeros(len(rows), dtype=int)
    for i, point in enumerate(xyz):
        for m, row in enumerate(rows):
            if ref_inside(point, row):
                ref_counts[m] += 1
                if ref_index[i] < 0:
                    ref_index[i] = m
    np.testing.assert_array_equal(index, ref_index)
    np.testing.assert_array_equal(counts, ref_counts)
    assert (ref_index >= 0).sum() > 100 and ref_counts.sum() > (ref_index >= 0).sum()  # overlaps exercised
    boxes = [Box3D.from_array(row) for row in rows]
    np.testing.assert_array_equal(points_in_boxes(xyz, boxes), index)
    with_intensity = np.column_stack([xyz, np.zeros(len(xyz))])
    np.testing.assert_array_equal(points_in_boxes(with_intensity, rows), index)


def test_a_point_on_any_face_of_a_box_is_inside() -> None:
    """As documented: on a face counts as inside. A ±x face was missed where cx ± the box's reach rounded
    short of it (0.1 − (−0.5) ≤ 0.6 exactly, but −0.5 + 0.6 is 0.09999999999999998); the ±y and ±z
    faces, tested exactly, were not."""
    box = Box3D(center=[-0.5, 0.0, 0.0], size=[1.2, 1.0, 1.0], heading=0.0)
    on_faces = np.array([[0.1, 0, 0], [-0.5, 0.5, 0], [-0.5, -0.5, 0], [-0.5, 0, 0.5], [-0.5, 0, -0.5]])
    assert float(np.abs(on_faces[0, 0] - box.center[0])) <= 0.6  # on the face for the exact test
    assert points_in_boxes(on_faces, [box]).tolist() == [0] * 5
    assert count_points_in_boxes(on_faces, [box]).tolist() == [5]
    beyond = on_faces + np.array([[1e-9, 0, 0], [0, 1e-9, 0], [0, -1e-9, 0], [0, 0, 1e-9], [0, 0, -1e-9]])
    assert points_in_boxes(beyond, [box]).tolist() == [-1] * 5


def test_points_in_boxes_empty_and_bad_input() -> None:
    rows = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    assert points_in_boxes(np.zeros((0, 3)), rows).shape == (0,)
    assert count_points_in_boxes(np.zeros((0, 3)), rows).tolist() == [0]
    assert points_in_boxes(np.zeros((5, 3)), []).tolist() == [-1] * 5
    assert count_points_in_boxes(np.zeros((5, 3)), np.zeros((0, 7))).shape == (0,)
    assert points_in_boxes([[1.0, 1.0, 1.0], [1.01, 0.0, 0.0]], rows).tolist() == [0, -1]  # faces inside
    with pytest.raises(ValueError, match=r"\[M, 7\]"):
        points_in_boxes(np.zeros((5, 3)), np.zeros((2, 6)))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        points_in_boxes(np.zeros(5), rows)


# ------------------------------------------------------------------------------------------------
# Ignore regions


def test_ignore_regions_match_the_reference(rng: np.random.Generator) -> None:
    calib = Calibration.canonical()
    regions = IgnoreRegions(bboxes=np.array([[500, 150, 700, 220], [100, 200, 300, 370]]), calib=calib)
    xyz = rng.uniform([-40, -30, -3], [60, 30, 2], size=(2000, 3))
    mask = regions.contains_points(xyz)
    rect = ref_velo_to_rect(calib, xyz)
    uv = ref_project(calib, xyz)
    expected = np.zeros(len(xyz), dtype=bool)
    for i in range(len(xyz)):
        if rect[i, 2] + calib.P2[2, 3] > 0:
            u, v = uv[i]
            expected[i] = any(x1 <= u <= x2 and y1 <= v <= y2 for x1, y1, x2, y2 in regions.bboxes)
    np.testing.assert_array_equal(mask, expected)
    assert 10 < expected.sum()
    # A point behind the camera whose (sign-flipped) projection lands in a region is not ignored.
    # K q + t = −(K p + t): q has the same dehomogenised pixel as p, with negative depth.
    p = calib.velo_to_rect(xyz[expected][:1])[0]
    k, t = calib.P2[:, :3], calib.P2[:, 3]
    mirrored = calib.rect_to_velo((-p - 2 * np.linalg.solve(k, t))[None, :])
    np.testing.assert_allclose(ref_project(calib, mirrored), ref_project(calib, xyz[expected][:1]))
    assert not regions.contains_points(mirrored)[0]
    rows = np.column_stack([xyz[:5], np.ones((5, 3)), np.zeros(5)])
    np.testing.assert_array_equal(regions.contains_boxes(rows), expected[:5])
    empty = IgnoreRegions(bboxes=np.zeros((0, 4)), calib=calib)
    assert len(empty) == 0 and not empty.contains_points(xyz).any()
    assert regions.contains_points(np.zeros((0, 3))).shape == (0,)


# ------------------------------------------------------------------------------------------------
# Frames and the dataset (written with write_frame into tmp_path)


def _write_scene(split: Path, rng: np.random.Generator) -> tuple[Calibration, list[Box3D], Sweep]:
    calib = Calibration.canonical()
    boxes = [
        Box3D(center=[12.0, 1.0, -0.9], size=[4.2, 1.8, 1.6], heading=0.2),
        Box3D(center=[20.0, -3.0, -0.8], size=[0.8, 0.6, 1.8], heading=-1.0),
        Box3D(center=[30.0, 4.0, -0.1], size=[15.0, 2.6, 3.2], heading=0.0),
    ]
    points = [rng.uniform(-40, 40, size=(500, 3))]
    for box in boxes:
        inner = rng.uniform(-0.45, 0.45, size=(40, 3)) * box.size
        c, s = math.cos(box.heading), math.sin(box.heading)
        rotated = inner @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        points.append(rotated + box.center)
    xyz = np.concatenate(points)
    sweep = Sweep(
        points=np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32),
        ring=rng.integers(0, 64, len(xyz)).astype(np.int16),
    )
    labels = [box_to_label(b, t, calib) for b, t in zip(boxes, ["Car", "Pedestrian", "Tram"], strict=True)]
    labels.append(parse_label_line("DontCare -1 -1 -10 500 150 700 220 -1 -1 -1 -1000 -1000 -1000 -10"))
    write_frame(split, "000000", sweep, calib, labels)
    write_frame(split, 1, Sweep(points=sweep.points[:100]), calib, None)
    return calib, boxes, sweep


def test_dataset_reads_what_write_frame_wrote(tmp_path: Path, rng: np.random.Generator) -> None:
    split = tmp_path / "kitti" / "training"
    calib, boxes, sweep = _write_scene(split, rng)
    for root in (tmp_path / "kitti", split):
        dataset = KittiDataset(root)
        assert dataset.frame_ids == ("000000", "000001") and len(dataset) == 2
    frame = dataset[0]
    np.testing.assert_array_equal(frame.sweep.points, sweep.points)
    np.testing.assert_array_equal(frame.rings, sweep.ring)
    np.testing.assert_allclose(frame.calib.P2, calib.P2)
    assert [obj.cls for obj in frame.objects] == ["vehicle", "pedestrian", None]
    for obj, box in zip(frame.objects, boxes, strict=True):
        np.testing.assert_allclose(obj.box.center, box.center, atol=0.02)
        assert obj.num_points == count_points_in_boxes(frame.sweep.xyz, [obj.box])[0] >= 40
    assert len(frame.ignore) == 1 and frame.ignore.bboxes[0].tolist() == [500, 150, 700, 220]
    assert frame.boxes().shape == (3, 7)
    unlabelled = dataset.load_frame("000001")
    assert unlabelled.objects == () and unlabelled.label_path is None and unlabelled.rings is None
    assert len(unlabelled.ignore) == 0 and dataset[-1].frame_id == "000001"
    assert [f.frame_id for f in dataset] == ["000000", "000001"]
    with pytest.raises(IndexError):
        dataset[2]
    # a copy from a Mac leaves AppleDouble files beside each sweep: no frames (the folder was refused)
    (split / "velodyne" / "._000000.bin").write_bytes(b"\x00\x05\x16\x07")
    assert KittiDataset(split).frame_ids == ("000000", "000001")


def test_a_dataset_sweep_is_not_held_to_a_servers_point_limit(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    """The user's own files (a 128-beam sensor with dual returns: some 520 000 points) load for training,
    evaluation and int8 calibration; 300 000, a server's default for a request, refused them, naming a
    --max-points those commands do not have."""
    from service.sweep import DEFAULT_MAX_POINTS

    split = tmp_path / "big" / "training"
    calib, _, sweep = _write_scene(split, rng)
    many = np.resize(sweep.points, (DEFAULT_MAX_POINTS + 46_152, 4))
    write_frame(split, "000002", Sweep(points=many), calib, [])
    frame = KittiDataset(split).load_frame("000002")
    assert frame.sweep.num_points == DEFAULT_MAX_POINTS + 46_152
    with pytest.raises(DatasetError, match="more than the limit max_points=1000"):
        KittiDataset(split, max_points=1000).load_frame("000002")


def test_dataset_errors_name_the_path(tmp_path: Path, rng: np.random.Generator) -> None:
    with pytest.raises(DatasetError, match="missing: KITTI root folder not found"):
        KittiDataset(tmp_path / "missing")
    with pytest.raises(DatasetError, match="nor a folder holding training/"):
        KittiDataset(tmp_path)
    split = tmp_path / "training"
    _write_scene(split, rng)
    dataset = KittiDataset(tmp_path)
    with pytest.raises(DatasetError, match=r"velodyne/000009\.bin: sweep file not found"):
        dataset.load_frame("000009")
    with pytest.raises(DatasetError, match="frame id"):
        dataset.load_frame("../000000")
    rings = split / "rings" / "000000.npy"
    rings.write_bytes(b"")  # EOFError escaped
    with pytest.raises(DatasetError, match=r"rings/000000\.npy: not an \.npy array of laser ids"):
        dataset.load_frame("000000")
    with rings.open("wb") as f:  # a header claiming 10^12 ids: a 1.8 TiB allocation (MemoryError) before
        np.lib.format.write_array_header_1_0(f, {"descr": "<i2", "fortran_order": False, "shape": (10**12,)})
    with pytest.raises(DatasetError, match=r"rings/000000\.npy: (\(\d+,\) laser ids for a|not an \.npy)"):
        dataset.load_frame("000000")
    np.save(rings, np.zeros(3, dtype=np.int16))
    with pytest.raises(DatasetError, match=r"rings/000000\.npy: \(3,\) laser ids for a sweep of \d+ points"):
        dataset.load_frame("000000")
    (split / "calib" / "000001.txt").unlink()
    with pytest.raises(DatasetError, match=r"calib/000001\.txt: calibration file not found"):
        dataset.load_frame("000001")
    (split / "label_2" / "000000.txt").write_text("Car 0 0\n")
    (split / "rings" / "000000.npy").unlink()
    with pytest.raises(LabelFormatError, match=r"000000\.txt: line 1"):
        dataset.load_frame("000000")
    for name in ("calib", "velodyne"):
        (split / name).rename(split / f"{name}_gone")
        with pytest.raises(DatasetError, match=rf"training/{name}: folder not found"):
            KittiDataset(split)
        (split / f"{name}_gone").rename(split / name)


def test_module_is_torch_free() -> None:
    code = "import model_export.data.kitti, sys; assert 'torch' not in sys.modules, 'torch imported'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


# ------------------------------------------------------------------------------------------------
# The real KITTI frames


@pytest.fixture(scope="module")
def real_frames(kitti_dir: Path) -> list:
    return list(KittiDataset(kitti_dir))


def _distance_to_footprint(xy: np.ndarray, box: Box3D) -> np.ndarray:
    c, s = math.cos(box.heading), math.sin(box.heading)
    d = xy - box.center[:2]
    along = np.abs(c * d[:, 0] + s * d[:, 1]) - box.size[0] / 2
    across = np.abs(-s * d[:, 0] + c * d[:, 1]) - box.size[1] / 2
    return np.hypot(np.maximum(along, 0.0), np.maximum(across, 0.0))


@pytest.mark.kitti
def test_real_labels_read_back_byte_for_byte(kitti_dir: Path, tmp_path: Path) -> None:
    for path in sorted((kitti_dir / "training" / "label_2").glob("*.txt")):
        write_label_file(tmp_path / path.name, read_label_file(path))
        assert (tmp_path / path.name).read_text() == path.read_text()
    for path in sorted((kitti_dir / "training" / "calib").glob("*.txt")):
        write_calib(tmp_path / path.name, read_calib(path))
        assert (tmp_path / path.name).read_text() == path.read_text()


@pytest.mark.kitti
def test_real_objects_contain_points_and_classes_map(real_frames: list, kitti_dir: Path) -> None:
    spec = {"Car": "vehicle", "Van": "vehicle", "Truck": "vehicle", "Pedestrian": "pedestrian"}
    spec |= {"Person_sitting": "pedestrian", "Cyclist": "bike", "Tram": None, "Misc": None}
    total = 0
    for frame in real_frames:
        types = [line.split()[0] for line in frame.label_path.read_text().splitlines() if line.strip()]
        assert [obj.label.type for obj in frame.objects] == [t for t in types if t != "DontCare"]
        assert len(frame.ignore) == types.count("DontCare")
        for obj in frame.objects:
            assert obj.cls == spec[obj.label.type]
            inside = points_in_boxes(frame.sweep.xyz, [obj.box]) == 0
            assert obj.num_points == inside.sum() >= 1, (frame.frame_id, obj.label.type)
            total += 1
    assert total >= 5


@pytest.mark.kitti
def test_real_difficulties(real_frames: list) -> None:
    seen = set()
    for frame in real_frames:
        for obj in frame.objects:
            fields = format_label_line(obj.label).split()
            truncated, occluded, height = (
                float(fields[1]),
                int(fields[2]),
                float(fields[7]) - float(fields[5]),
            )
            if height >= 40 and occluded <= 0 and truncated <= 0.15:
                expected = Difficulty.EASY
            elif height >= 25 and occluded <= 1 and truncated <= 0.30:
                expected = Difficulty.MODERATE
            elif height >= 25 and occluded <= 2 and truncated <= 0.50:
                expected = Difficulty.HARD
            else:
                expected = None
            assert obj.difficulty is expected
            seen.add(expected)
    assert len(seen) >= 2


@pytest.mark.kitti
def test_real_boxes_sit_on_the_ground(real_frames: list) -> None:
    checked = 0
    for frame in real_frames:
        xyz = frame.sweep.xyz.astype(np.float64)
        for obj in frame.objects:
            box = obj.box
            distance = _distance_to_footprint(xyz[:, :2], box)
            ring = (distance >= 0.5) & (distance <= 3.0) & (xyz[:, 2] < box.center[2])
            if ring.sum() < 10:
                continue  # far objects: too few returns around them to tell the ground
            # The ring also catches walls, bushes and other objects, all above the road; a low
            # percentile picks the road surface and survives a few stray low returns.
            ground = np.percentile(xyz[ring, 2], 10)
            assert abs(box.bottom_z - ground) < 0.3, (frame.frame_id, obj.label.type, box.bottom_z, ground)
            checked += 1
    assert checked >= 4


@pytest.mark.kitti
def test_real_sensor_height(real_frames: list) -> None:
    for frame in real_frames:
        xyz = frame.sweep.xyz.astype(np.float64)
        near = xyz[(np.hypot(xyz[:, 0], xyz[:, 1]) < 10.0) & (xyz[:, 2] < -1.0)]
        # A plane z = a + b·x + c·y fitted to the road around the car: started level at the median
        # height (the road is most of what lies below −1 m within 10 m), then refitted on its
        # inliers. The road right under the car is not seen, so its height is the plane's at (0, 0).
        coef = np.array([np.median(near[:, 2]), 0.0, 0.0])
        for _ in range(3):
            design = np.column_stack([np.ones(len(near)), near[:, :2]])
            road = near[np.abs(near[:, 2] - design @ coef) < 0.1]
            coef, *_ = np.linalg.lstsq(
                np.column_stack([np.ones(len(road)), road[:, :2]]), road[:, 2], rcond=None
            )
        assert len(road) > 1000
        assert -coef[0] == pytest.approx(1.73, abs=0.12), frame.frame_id


@pytest.mark.kitti
def test_real_boxes_project_onto_their_2d_boxes(real_frames: list) -> None:
    checked = 0
    for frame in real_frames:
        for obj in frame.objects:
            if obj.label.occluded != 0 or obj.label.truncated != 0:
                continue
            uv, depth = frame.calib.project_velo(obj.box.corners_3d())
            assert (depth > 0).all()
            projected = np.concatenate([uv.min(axis=0), uv.max(axis=0)])
            assert bbox_iou(projected, obj.label.bbox) > 0.7, (frame.frame_id, obj.label.type)
            rewritten = box_to_label(obj.box, obj.label.type, frame.calib).bbox
            assert bbox_iou(rewritten, obj.label.bbox) > 0.7
            checked += 1
    assert checked >= 3


@pytest.mark.kitti
def test_real_boxes_agree_with_the_project_csv(real_frames: list, kitti_stats: Path) -> None:
    """The shared CSV converted every KITTI label to the LiDAR frame on its own (3 decimals; its
    yaw is −rotation_y − π/2, so the heading may differ by the calibration's ~0.01 rad yaw)."""
    path = kitti_stats
    with path.open() as fp:
        rows = [row for row in csv.DictReader(fp) if row["frame"] in {f.frame_id for f in real_frames}]
    compared = 0
    for frame in real_frames:
        mine = [row for row in rows if row["frame"] == frame.frame_id]
        if not mine:
            continue
        assert [row["cls"] for row in mine] == [obj.label.type for obj in frame.objects]
        for row, obj in zip(mine, frame.objects, strict=True):
            expected = [float(row[k]) for k in ("x", "y", "z")]
            np.testing.assert_allclose(obj.box.center, expected, atol=2e-3)
            assert math.remainder(obj.box.heading - float(row["yaw"]), 2 * math.pi) == pytest.approx(
                0, abs=0.02
            )
            compared += 1
    assert compared >= 5
