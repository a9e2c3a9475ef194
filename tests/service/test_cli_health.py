"""``lasernet health``: which URL it asks, and its exit status without a server or with bad settings."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from service.cli_health import ready_url
from tests.service.grpc_helpers import unused_port


@pytest.mark.parametrize(
    ("host", "tls", "url"),
    [
        ("0.0.0.0", False, "http://127.0.0.1:8000/v2/health/ready"),
        ("", False, "http://127.0.0.1:8000/v2/health/ready"),
        ("::", True, "https://[::1]:8000/v2/health/ready"),
        ("127.0.0.1", True, "https://127.0.0.1:8000/v2/health/ready"),
        ("10.1.2.3", False, "http://10.1.2.3:8000/v2/health/ready"),
        ("fd00::7", False, "http://[fd00::7]:8000/v2/health/ready"),
        ("lidar-box.local", False, "http://lidar-box.local:8000/v2/health/ready"),
    ],
)
def test_the_url_is_the_servers_as_seen_from_this_machine(host: str, tls: bool, url: str) -> None:
    assert ready_url(host, 8000, tls) == url


def run_health(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """``lasernet health ARGS`` with these LASERNET_* settings (the container's HEALTHCHECK), in a folder
    that is not the repository's."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "health", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        cwd=Path(__file__).resolve().parent,
        timeout=60,
    )


def test_no_server_bad_settings_and_bad_flags_exit_1_with_one_line() -> None:
    """Docker reads 1 as unhealthy and reserves 2: every failure is 1, with the reason on stderr."""
    with unused_port() as port:
        nobody = run_health(env={"LASERNET_HTTP_PORT": str(port)})
        assert nobody.returncode == 1 and f"http://127.0.0.1:{port}/v2/health/ready" in nobody.stderr
        assert len(nobody.stderr.strip().splitlines()) == 1
        bad = run_health(env={"LASERNET_HTTP_PORT": "eighty"})
        assert bad.returncode == 1 and "LASERNET_HTTP_PORT" in bad.stderr and "Traceback" not in bad.stderr
        for given in (f"http://127.0.0.1:{port}/", f"http://127.0.0.1:{port}/v2/health/ready"):
            url = run_health("--url", given, env={})  # the base URL, or the readiness URL itself
            assert url.returncode == 1 and f"http://127.0.0.1:{port}/v2/health/ready:" in url.stderr
    # port 0: serve took a free port the settings cannot tell; asked of port 0 it read as "refused"
    anywhere = run_health(env={"LASERNET_HTTP_PORT": "0"})
    assert (
        anywhere.returncode == 1
        and "LASERNET_HTTP_PORT is 0" in anywhere.stderr
        and "--url" in anywhere.stderr
    )
    for flags in (
        ["--timeout", "0"],
        ["--timeout", "inf"],
        ["--timeout", "nan"],
        ["--url", "ftp://127.0.0.1:21"],
    ):
        refused = run_health(*flags, env={})
        assert refused.returncode == 1 and "Traceback" not in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    # argparse's own refusals (its usage line, then the error) exited 2
    for flags, reason in ((["--timeout", "abc"], "invalid float value: 'abc'"), (["--no-such"], "--no-such")):
        refused = run_health(*flags, env={})
        assert refused.returncode == 1, refused.stderr
        assert reason in refused.stderr.strip().splitlines()[-1] and "Traceback" not in refused.stderr


@contextlib.contextmanager
def _one_connection(answer: Callable[[socket.socket], None]) -> Iterator[int]:
    """A loopback port whose first connection ``answer`` serves on a thread, after reading the request
    (up to 1 KiB); yields the port."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()

        def serve() -> None:
            connection, _ = listener.accept()
            with connection:
                connection.recv(1024)
                answer(connection)

        threading.Thread(target=serve, daemon=True).start()
        yield listener.getsockname()[1]


def test_a_port_where_something_else_answers_is_not_ready() -> None:
    """LASERNET_HTTP_PORT pointed at the gRPC port, say: an answer that is not HTTP is exit 1, one line."""

    def garbage(connection: socket.socket) -> None:
        connection.sendall(b"\x00\x00\x12\x04\x00\x00\x00\x00\x00 not http\r\n\r\n")

    with _one_connection(garbage) as port:
        result = run_health(env={"LASERNET_HTTP_PORT": str(port)})
    assert result.returncode == 1 and "not an HTTP answer" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_a_server_answering_a_line_at_a_time_is_not_ready_once_the_timeout_is_up() -> None:
    """--timeout bounds the whole answer: urllib's bounds each socket read, and a server sending a header
    line a second (a stalled event loop) held the check past its --timeout for as long as it went on."""
    stop = threading.Event()

    def trickle(connection: socket.socket) -> None:
        connection.sendall(b"HTTP/1.1 200 OK\r\n")
        while not stop.wait(0.3):
            connection.sendall(b"X-Slow: 1\r\n")

    with _one_connection(trickle) as port:
        start = time.monotonic()
        try:
            result = run_health("--url", f"http://127.0.0.1:{port}", "--timeout", "1", env={})
        finally:
            stop.set()
        elapsed = time.monotonic() - start
    assert result.returncode == 1 and "no whole answer within --timeout 1 s" in result.stderr, result.stderr
    assert elapsed < 8, elapsed  # the process's start-up, then 1 s


def test_a_ready_server_is_exit_0_even_with_a_proxy_set(tiny_model_path: Path) -> None:
    """The container's HEALTHCHECK runs where http_proxy may be set for other traffic: the probe must go
    straight to the server, not to a proxy (here a port nobody listens on)."""
    from service.detector import Detector
    from service.engine import DetectionEngine
    from service.rest import create_app
    from service.settings import ServiceSettings
    from tests.service.rest_helpers import running_server

    engine = DetectionEngine(ServiceSettings(), detector=Detector(tiny_model_path))
    engine.load()
    with unused_port() as dead, running_server(create_app(engine=engine)) as url:
        proxy = f"http://127.0.0.1:{dead}"
        env = {name: proxy for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY")}
        env |= {"no_proxy": "", "NO_PROXY": ""}
        result = run_health("--url", url, env=env)
    assert result.returncode == 0, result.stderr
