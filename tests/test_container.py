"""The container image, as a user gets it: built by scripts/container/build.py, run with buildah (the
host's network), asked over HTTP from outside with httpx and stopped with SIGTERM.

Slow (about a minute with the base image cached; the first build also makes the base image and
downloads the wheelhouse); needs buildah, podman, debootstrap and root, which .ci/run installs — skips
with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import numpy as np
import pytest

if TYPE_CHECKING:
    from service.detection import DetectionResult

REPO = Path(__file__).resolve().parents[1]
BUILD = REPO / "scripts" / "container" / "build.py"
BUILDAH = ("buildah", "--storage-driver", "vfs")
SWEEP_IN_CONTAINER = "/kitti/000000.bin"
# DESIGN.md's contract for one detection.
DETECTION_FIELDS = {
    "label", "score", "probability", "center", "z", "size", "heading", "corners", "sigma", "variance",
    "component", "num_points",
}  # fmt: skip
READY_TIMEOUT_S = 180.0

pytestmark = [pytest.mark.slow, pytest.mark.container]


def _buildah(*args: str, timeout: float = 120.0, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([*BUILDAH, *args], capture_output=True, text=True, timeout=timeout, check=False)
    if check and result.returncode != 0:
        pytest.fail(f"buildah {' '.join(args)} failed (exit {result.returncode}):\n{result.stderr[-4000:]}")
    return result


@pytest.fixture(scope="module")
def image() -> Iterator[str]:
    missing = [tool for tool in ("buildah", "podman", "debootstrap") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (apt-get install -y buildah podman debootstrap)")
    if os.geteuid() != 0:
        pytest.skip("building with buildah (vfs storage, chroot isolation) needs root here")
    tag = f"test-{uuid.uuid4().hex[:10]}"
    build = subprocess.run(
        [sys.executable, str(BUILD), "--tag", tag, "--quiet"],
        capture_output=True,
        text=True,
        timeout=1200,
        check=False,
        cwd="/",
    )
    if build.returncode != 0:
        pytest.fail(
            f"build.py failed (exit {build.returncode}):\n{build.stdout[-2000:]}\n{build.stderr[-6000:]}"
        )
    name = f"localhost/lasernet:{tag}"
    yield name
    _buildah("rmi", "--force", name, check=False)


@pytest.fixture
def container(image: str, kitti_dir: Path) -> Iterator[tuple[str, Path]]:
    """A working container of the image and the host folder holding 000000.bin (bound read-only at
    /kitti for the commands run in it)."""
    name = f"lasernet-test-{uuid.uuid4().hex[:10]}"
    _buildah("from", "--name", name, image)
    try:
        yield name, kitti_dir / "training" / "velodyne"
    finally:
        _buildah("rm", name, check=False)


def _run_in(container: tuple[str, Path], *command: str, env: dict[str, str] | None = None) -> list[str]:
    """The ``buildah run`` command line for ``command`` in the working container, 000000.bin's folder
    bound read-only at /kitti."""
    name, velodyne = container
    options = ["--isolation", "chroot", "--volume", f"{velodyne}:/kitti:ro"]
    for key, value in (env or {}).items():
        options += ["--env", f"{key}={value}"]
    return [*BUILDAH, "run", *options, name, "--", *command]


#: what a run may change in the root file system: buildah's own mounts and files for each run, and the
#: scratch folder the Kubernetes manifest mounts writable (its root file system is read-only)
_WRITABLE = ("tmp", "run", "dev", "proc", "sys", "kitti", "etc/hosts", "etc/hostname", "etc/resolv.conf")


def _root_files(container: tuple[str, Path]) -> dict[str, tuple[int, int]]:
    """Every file and folder of the working container's root file system but :data:`_WRITABLE`:
    path → (size, mtime in ns)."""
    name, _ = container
    root = Path(_buildah("mount", name).stdout.strip())
    files: dict[str, tuple[int, int]] = {}
    for folder, folders, names in os.walk(root):
        relative = Path(folder).relative_to(root).as_posix()
        if relative == ".":
            folders[:] = [f for f in folders if f not in _WRITABLE]
        for entry in (*folders, *names):
            path = entry if relative == "." else f"{relative}/{entry}"
            if path in _WRITABLE:
                continue
            info = os.lstat(os.path.join(folder, entry))
            files[path] = (info.st_size, info.st_mtime_ns)
    # the walk saw the image (a mount point left empty would compare equal to anything)
    assert any(path.endswith("site-packages/service/__init__.py") for path in files), sorted(files)[:20]
    return files


def _assert_nothing_written(container: tuple[str, Path], before: dict[str, tuple[int, int]]) -> None:
    """deploy/k8s runs the image with a read-only root file system (/tmp writable): what ran here wrote
    nowhere else."""
    after = _root_files(container)
    changed = sorted(path for path in before.keys() | after.keys() if before.get(path) != after.get(path))
    assert not changed, f"written outside /tmp (read-only under deploy/k8s): {changed[:20]}"


#: serve's line once both servers listen (port 0 picks free ones), naming the ports it bound.
LISTENING = re.compile(r"listening: REST http://127\.0\.0\.1:(\d+)  gRPC 127\.0\.0\.1:(\d+)")


def _bound_ports(log: list[str], server: subprocess.Popen[str], deadline: float) -> tuple[int, int]:
    """The REST and gRPC ports a ``lasernet serve`` started on port 0 announces in ``log`` (filled by a
    reader thread). Picking a free port here and handing it to the server would race with any other
    process on the machine that binds one meanwhile: chroot isolation shares this machine's network."""
    while True:
        for line in list(log):
            if match := LISTENING.search(line):
                return int(match[1]), int(match[2])
        assert server.poll() is None, "lasernet serve exited before it listened:\n" + "".join(log)
        assert time.monotonic() < deadline, "lasernet serve did not listen in time:\n" + "".join(log)
        time.sleep(0.05)


def _host_detection(sweep: Path) -> tuple[str, DetectionResult]:
    """The model's name and what the library on this machine detects in the sweep with the model the
    image ships (the repository's; ``$LASERNET_MODEL`` is not looked at)."""
    from service.detector import Detector
    from service.sweep import read_sweep

    detector = Detector(REPO / "models" / "lasernet.onnx")
    return detector.metadata.model_name, detector.detect(read_sweep(sweep))


def _assert_same_detections(served: list[dict], expected: DetectionResult) -> None:
    assert served, "no detections in a sweep where the shipped model finds vehicles"
    assert len(served) == len(expected.detections)
    for got, want in zip(served, expected.detections, strict=True):
        assert DETECTION_FIELDS <= got.keys()
        assert got["label"] == want.label
        np.testing.assert_allclose(got["center"], want.center, atol=1e-3)
        np.testing.assert_allclose(got["size"], want.size, atol=1e-3)
        assert got["score"] == pytest.approx(want.score, rel=1e-3)


def test_image_config_runs_lasernet_serve_as_a_non_root_user_with_a_health_check(image: str) -> None:
    config = json.loads(_buildah("inspect", "--type", "image", image).stdout)["Docker"]["config"]
    assert config["Entrypoint"] == ["lasernet"]
    # Every interface through the setting, not a flag, so that LASERNET_HOST can still change it.
    assert config["Cmd"] == ["serve"] and "LASERNET_HOST=0.0.0.0" in config["Env"]
    assert {"8000/tcp", "50051/tcp"} <= set(config["ExposedPorts"])
    assert config["User"] and not config["User"].startswith(("0", "root"))
    # The check that reads serve's own settings (port, TLS), run below against a serving container.
    assert config["Healthcheck"]["Test"][:3] == ["CMD", "lasernet", "health"]


def test_image_has_no_torch_runs_as_non_root_and_detects_with_the_packaged_model(
    container: tuple[str, Path], kitti_dir: Path
) -> None:
    probe = "import importlib.util, os; print(os.getuid(), importlib.util.find_spec('torch') is None)"
    result = subprocess.run(
        _run_in(container, "python", "-c", probe), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    uid, no_torch = result.stdout.split()
    assert int(uid) != 0
    assert no_torch == "True", "torch is importable in the serving image"
    # deploy/k8s's preStop hook runs `sleep` in this image
    assert subprocess.run(_run_in(container, "sleep", "0"), timeout=60).returncode == 0
    before = _root_files(container)  # after a first run: buildah's own files are there

    # No --model and no $LASERNET_MODEL: the model installed with the package.
    result = subprocess.run(
        _run_in(container, "lasernet", "detect", SWEEP_IN_CONTAINER, "--top", "0"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    answer = json.loads(result.stdout)
    assert "/site-packages/service/models/" in answer["model"]["path"]
    model_name, expected = _host_detection(kitti_dir / "training" / "velodyne" / "000000.bin")
    assert answer["model"]["name"] == model_name
    _assert_same_detections(answer["detections"], expected)

    # The other shipped files at the image's stable /models path, as LASERNET_MODEL names them
    for name, precision in (("lasernet-int8-w7.onnx", "int8-qdq-w7"), ("lasernet-fp32.onnx", "fp32")):
        result = subprocess.run(
            _run_in(
                container, "lasernet", "detect", SWEEP_IN_CONTAINER, env={"LASERNET_MODEL": f"/models/{name}"}
            ),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert result.returncode == 0, result.stderr
        assert json.loads(result.stdout)["model"]["precision"] == precision
    _assert_nothing_written(container, before)


def test_serves_a_kitti_sweep_over_http_and_drains_on_sigterm(
    container: tuple[str, Path], kitti_dir: Path
) -> None:
    sweep = kitti_dir / "training" / "velodyne" / "000000.bin"
    # LASERNET_HOST over the image's 0.0.0.0 (chroot isolation shares this machine's network); port 0
    # for both servers, which name the ports they bound.
    env = {"LASERNET_HTTP_PORT": "0", "LASERNET_GRPC_PORT": "0", "LASERNET_HOST": "127.0.0.1"}
    assert subprocess.run(_run_in(container, "true"), timeout=60).returncode == 0
    before = _root_files(container)  # after a first run: buildah's own files are there
    # chroot isolation has no pid namespace: the shell's $$ is the server's pid on this machine too.
    command = _run_in(container, "sh", "-c", 'echo "$$"; exec lasernet serve', env=env)
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    pid = None
    try:
        assert server.stdout is not None
        first = server.stdout.readline()
        reader = threading.Thread(target=lambda: log.extend(server.stdout), daemon=True)
        reader.start()
        assert first.strip().isdigit(), f"no pid from the container: {first!r}"
        pid = int(first)

        deadline = time.monotonic() + READY_TIMEOUT_S
        http_port, grpc_port = _bound_ports(log, server, deadline)
        assert http_port != 0 and grpc_port != 0
        # The image's health check reads the same settings as serve: here, the ports it bound.
        env |= {"LASERNET_HTTP_PORT": str(http_port), "LASERNET_GRPC_PORT": str(grpc_port)}
        base = f"http://127.0.0.1:{http_port}"
        while True:
            assert server.poll() is None, "lasernet serve exited before it was ready:\n" + "".join(log)
            assert time.monotonic() < deadline, "not ready in time:\n" + "".join(log)
            try:
                if httpx.get(f"{base}/v2/health/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.25)
        assert httpx.get(f"{base}/v2/health/live", timeout=5).status_code == 200

        healthcheck = _healthcheck(container)
        assert subprocess.run(_run_in(container, *healthcheck, env=env), timeout=60).returncode == 0

        data = sweep.read_bytes()
        response = httpx.post(
            f"{base}/v1/detect",
            content=data,
            headers={"Content-Type": "application/octet-stream"},
            timeout=120,
        )
        assert response.status_code == 200, response.text
        body = response.json()
        assert body["num_points"] == len(data) // 16
        assert body["timings"]["total_ms"] > 0
        model_name, expected = _host_detection(sweep)
        assert body["model"]["name"] == model_name
        _assert_same_detections(body["detections"], expected)

        # The image's C library is glibc (Debian slim), so serve tunes malloc there as it does here.
        assert any("malloc tuned (glibc)" in line for line in log), "".join(log)

        os.kill(pid, signal.SIGTERM)
        assert server.wait(timeout=60) == 0, "lasernet serve did not exit 0 on SIGTERM:\n" + "".join(log)
        # Nothing listens any more, and the image's health check says so.
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{base}/v2/health/live", timeout=2)
        assert subprocess.run(_run_in(container, *healthcheck, env=env), timeout=60).returncode != 0
        _assert_nothing_written(container, before)
    finally:
        if server.poll() is None:
            # Killing buildah alone would leave the server running outside any container.
            if pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            server.kill()
            server.wait(timeout=30)


def _healthcheck(container: tuple[str, Path]) -> list[str]:
    """The image's HEALTHCHECK as a command line (CMD-SHELL runs through /bin/sh -c)."""
    name, _ = container
    config = json.loads(_buildah("inspect", "--type", "container", name).stdout)["Docker"]["config"]
    kind, *rest = config["Healthcheck"]["Test"]
    return ["/bin/sh", "-c", rest[0]] if kind == "CMD-SHELL" else rest


def test_run_refuses_an_image_that_is_not_here_with_how_to_build_it() -> None:
    """``buildah from`` of a missing local image would go to a registry (none reachable from here) and fail
    with a pull error; run.py says which image is missing and the command that builds it."""
    if shutil.which("buildah") is None or os.geteuid() != 0:
        pytest.skip("needs buildah and root (apt-get install -y buildah, as .ci/run does)")
    tag = f"missing-{uuid.uuid4().hex[:10]}"
    result = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "container" / "run.py"), "--tag", tag, "--", "true"],
        capture_output=True, text=True, timeout=120, check=False, cwd="/",
    )  # fmt: skip
    assert result.returncode == 1
    assert f"no image localhost/lasernet:{tag} here" in result.stderr
    assert f"scripts/container/build.py --tag {tag}" in result.stderr
