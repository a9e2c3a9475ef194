"""The client extra is enough for a vehicle logger: service.client and `lasernet replay` run without the
serving runtime (onnxruntime, FastAPI, pydantic, Prometheus, Pillow), which ``pip install lasernet[client]``
leaves out."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

#: What the serve extra adds to the client's (by top-level module): none of it may be needed.
_SERVE_ONLY = (
    "onnxruntime", "fastapi", "starlette", "uvicorn", "httptools", "uvloop", "orjson", "pydantic",
    "pydantic_settings", "prometheus_client", "PIL", "grpc_reflection", "torch",
)  # fmt: skip

_BLOCKED_RUN = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {_SERVE_ONLY!r}:
            raise ModuleNotFoundError("not in the client extra: " + name, name=name)
sys.meta_path.insert(0, Block())
from service.cli import main
raise SystemExit(main(sys.argv[1:]))
"""


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _BLOCKED_RUN, *args], capture_output=True, text=True, timeout=60
    )


def test_replay_runs_with_the_client_extra_alone(tmp_path: Path) -> None:
    assert _run("replay", "--help").returncode == 0
    sweeps = tmp_path / "velodyne"
    sweeps.mkdir()
    (sweeps / "000000.bin").write_bytes(b"\0" * 16 * 10)
    # Nothing listens on port 1: replay gets as far as the connection and says why it stops there.
    done = _run(
        "replay",
        str(tmp_path),
        "--server",
        "127.0.0.1:1",
        "--connect-timeout",
        "1",
        "--out",
        str(tmp_path / "o.jsonl"),
    )
    assert done.returncode == 2, done.stderr
    assert "cannot reach the LaserNet server at 127.0.0.1:1" in done.stderr
    assert "not in the client extra" not in done.stderr and "Traceback" not in done.stderr


def test_a_command_that_needs_the_serve_extra_says_so_in_one_line(tmp_path: Path) -> None:
    sweep = tmp_path / "000000.bin"
    sweep.write_bytes(b"\0" * 16 * 10)
    done = _run("detect", str(sweep))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    # a command that works: lasernet is on no package index, so 'pip install "lasernet[serve]"' did not
    assert 'pip install ".[serve]" in the lasernet checkout' in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_the_client_extra_lists_what_the_client_imports() -> None:
    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    client = {req.split(">")[0].split("=")[0].strip() for req in project["optional-dependencies"]["client"]}
    assert {"grpcio", "protobuf", "grpcio-health-checking"} <= client
    assert "lasernet[client]" in project["optional-dependencies"]["serve"]
