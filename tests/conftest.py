"""Shared fixtures. Real KITTI frames come from ``LASERNET_KITTI_DIR`` (set by .ci/run to
``../shared/data/kitti``); tests that need them skip with the reason when it is not set."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

#: Variables the service or its client read besides ServiceSettings' own (``LASERNET_`` + field name).
_SERVICE_VARIABLES = ("LASERNET_API_KEY", "LASERNET_MALLOC_TUNING")


def pytest_configure(config: pytest.Config) -> None:
    """Drop the service's ``LASERNET_*`` settings from the environment before any test runs.

    ServiceSettings is a pydantic BaseSettings: even ``ServiceSettings(model=...)`` inside a test reads the
    environment, and so does every ``lasernet serve`` a test starts. A developer's shell with
    ``LASERNET_API_KEYS`` or ``LASERNET_GRPC_PORT`` set would otherwise fail every REST and gRPC test with
    401s or a taken port. The data locations (``LASERNET_KITTI_DIR``, ``LASERNET_KITTI_STATS``,
    ``LASERNET_CACHE_DIR``) are not settings and stay; a test that wants a setting from the environment sets
    it with ``monkeypatch.setenv``.
    """
    from service.settings import ENV_PREFIX, ServiceSettings

    names = {ENV_PREFIX + field.upper() for field in ServiceSettings.model_fields} | set(_SERVICE_VARIABLES)
    for name in sorted(names & set(os.environ)):
        del os.environ[name]


def _kitti_dir() -> Path | None:
    value = os.environ.get("LASERNET_KITTI_DIR")
    if not value:
        return None
    # Absolute, so a relative setting (the README's ../shared/data/kitti) also reaches the tests that hand the
    # path to another process in another folder (buildah's --volume refuses a relative one).
    return Path(value).resolve()


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    """The KITTI object layout root (``training/velodyne``, ``training/label_2``, ``training/calib``)."""
    root = _kitti_dir()
    if root is None:
        pytest.skip("LASERNET_KITTI_DIR is not set: point it at a KITTI layout (e.g. ../shared/data/kitti)")
    if not (root / "training" / "velodyne").is_dir():
        pytest.skip(f"LASERNET_KITTI_DIR={root} has no training/velodyne folder")
    return root


@pytest.fixture(scope="session")
def kitti_stats() -> Path:
    """KITTI's training-label statistics CSV (``LASERNET_KITTI_STATS``, set by .ci/run to
    ``../shared/data/kitti_train_labels_lidar.csv``), the file the simulator samples scenes from."""
    value = os.environ.get("LASERNET_KITTI_STATS")
    if not value:
        pytest.skip("LASERNET_KITTI_STATS is not set (e.g. ../shared/data/kitti_train_labels_lidar.csv)")
    path = Path(value).resolve()
    if not path.is_file():
        pytest.skip(f"LASERNET_KITTI_STATS={value} is not a file")
    return path


@pytest.fixture(scope="session")
def kitti_bins(kitti_dir: Path) -> list[Path]:
    """The real KITTI velodyne sweeps, sorted by frame id."""
    paths = sorted((kitti_dir / "training" / "velodyne").glob("*.bin"))
    if not paths:
        pytest.skip(f"no .bin sweeps under {kitti_dir}/training/velodyne")
    return paths


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20190615)


@pytest.fixture(scope="session")
def tiny_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny randomly initialised exported LaserNet (fast; a few detections per simulated sweep)."""
    pytest.importorskip("torch", reason="exporting the tiny test model needs torch (the train extra)")
    from tests.model_fixtures import export_tiny

    return export_tiny(tmp_path_factory.mktemp("tiny-model") / "tiny.onnx")


@pytest.fixture(scope="session")
def flip_tiny_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random LaserNet with more foreground (3 % of a sweep's pixels) than :func:`tiny_model_path`:
    averaged with the mirror image (flip averaging), the default's random logits even out and it finds
    nothing in a sweep of the built-in statistics; this one finds tens of boxes."""
    pytest.importorskip("torch", reason="exporting the tiny test model needs torch (the train extra)")
    from model_export.export import export_onnx
    from tests.model_fixtures import tiny_model

    path = tmp_path_factory.mktemp("flip-tiny-model") / "tiny.onnx"
    export_onnx(tiny_model(0, foreground=0.03), path)
    return path


@pytest.fixture(scope="session")
def builtin_sweep():
    """Simulated frame 3 of the front 90° from the built-in statistics (x, y, z, intensity, ring): the same
    sweep whether LASERNET_KITTI_STATS is set or not."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame

    return simulate_frame(3, stats=builtin_stats()).sweep


@pytest.fixture(scope="session")
def simulated_sweep():
    """A simulated sweep of the front 90° (KITTI's sensor, ~35 000 points, x, y, z, intensity; no ring
    column, as a .bin file has none): for tests that need a realistic sweep but not a real one, so that
    they run without ``LASERNET_KITTI_DIR``."""
    from model_export.data.kitti_stats import builtin_stats
    from model_export.data.simulator import simulate_frame
    from service.sweep import Sweep

    # the built-in statistics: the same sweep whether LASERNET_KITTI_STATS is set or not
    return Sweep(simulate_frame(7, stats=builtin_stats()).sweep.points)
