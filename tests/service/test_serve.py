"""``lasernet serve``: both servers in one process, start-up failures, and draining on SIGTERM."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import signal
import socket
import ssl
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from service.engine import DetectionEngine
from service.settings import ServiceSettings, misspelled_variables
from tests.model_fixtures import with_image_width
from tests.service.grpc_helpers import wait_until

_LISTENING = re.compile(r"listening: REST (https?)://[\d.]+:(\d+)\s+gRPC [\d.]+:(\d+)")


def _serve(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **(env or {})},
        cwd=Path(__file__).resolve().parent,  # not the repository root: nothing may depend on it
    )


def _ports(process: subprocess.Popen[str], log: list[str], timeout: float = 30.0) -> tuple[int, int]:
    """Read the server's log until it says where it listens; keeps reading into ``log`` afterwards."""
    found: dict[str, tuple[int, int]] = {}
    ready = threading.Event()

    def read() -> None:
        for line in process.stdout:  # type: ignore[union-attr]
            log.append(line)
            match = _LISTENING.search(line)
            if match and not found:
                found["ports"] = (int(match.group(2)), int(match.group(3)))
                ready.set()
        ready.set()

    threading.Thread(target=read, daemon=True).start()
    assert ready.wait(timeout), "the server did not report its ports:\n" + "".join(log)
    assert "ports" in found, "the server exited before listening:\n" + "".join(log)
    return found["ports"]


@contextmanager
def _running(
    *args: str, env: dict[str, str] | None = None
) -> Iterator[tuple[subprocess.Popen[str], list[str], int, int]]:
    """``lasernet serve ARGS`` until it says where it listens: (process, its log so far, http and gRPC
    ports); killed on the way out if the test did not stop it."""
    process = _serve(*args, env=env)
    log: list[str] = []
    try:
        yield (process, log, *_ports(process, log))
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def _wait_ready(base: str, timeout: float = 30.0, verify: bool | ssl.SSLContext = True) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/v2/health/ready", timeout=1, verify=verify).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise AssertionError("the server never became ready")


def _health(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    from tests.service.test_cli_health import run_health

    return run_health("--timeout", "5", env=env)


def test_serve_answers_rest_and_grpc_then_exits_0_on_sigterm(tiny_model_path, simulated_sweep):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from service.protos import detector_pb2, detector_pb2_grpc

    with _running("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0") as running:
        process, log, http_port, grpc_port = running
        base = f"http://127.0.0.1:{http_port}"
        assert httpx.get(f"{base}/v2/health/live", timeout=5).status_code == 200
        _wait_ready(base)
        data = simulated_sweep.points.astype("<f4").tobytes()
        rest = httpx.post(
            f"{base}/v1/detect",
            content=data,
            headers={"content-type": "application/octet-stream"},
            timeout=30,
        )
        assert rest.status_code == 200, rest.text
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
            assert health.status == health_pb2.HealthCheckResponse.SERVING
            answer = detector_pb2_grpc.DetectorStub(channel).Detect(
                detector_pb2.DetectRequest(frame_id="000000", points=data), timeout=30
            )
        # One engine behind both: the same sweep gives the same boxes over either transport.
        assert answer.frame_id == "000000"
        assert len(answer.detections) == len(rest.json()["detections"])
        for mine, theirs in zip(answer.detections, rest.json()["detections"], strict=True):
            assert mine.label == theirs["label"]
            np.testing.assert_allclose([mine.center_x, mine.center_y], theirs["center"], atol=1e-4)
        # The health check finds the server from the same settings (a server on every interface is
        # asked on loopback), and fails once nothing listens there.
        everywhere = {"LASERNET_HTTP_PORT": str(http_port), "LASERNET_HOST": "0.0.0.0"}
        assert _health(everywhere).returncode == 0, _health(everywhere).stderr
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    gone = _health(everywhere)
    assert gone.returncode == 1 and f"http://127.0.0.1:{http_port}/v2/health/ready" in gone.stderr, (
        gone.stderr
    )
    text = "".join(log)
    assert "draining" in text and "Traceback" not in text
    assert "settings:" not in text  # the default limits agree with each other
    assert "authentication off: no API key set" in text  # an open server says so
    # The serve extras' C parser and libuv loop are what auto picks (and the log says so).
    assert "(HTTP parser httptools, event loop uvloop)" in text
    if platform.libc_ver()[0] == "glibc":  # the default: malloc tuned, and the log says how
        assert "malloc tuned (glibc): mmap threshold 32 MiB, trim threshold 128 MiB" in text


def _read_response(sock: socket.socket) -> bytes:
    """One whole HTTP/1.1 response with a content-length from ``sock``, the connection left open."""
    answer = b""
    while b"\r\n\r\n" not in answer:
        chunk = sock.recv(65536)
        assert chunk, answer
        answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    length = int(re.search(rb"(?i)content-length: *(\d+)", head).group(1))
    while len(body) < length:
        chunk = sock.recv(65536)
        assert chunk, answer
        body += chunk
    return head + b"\r\n\r\n" + body


def _exchange(port: int, data: bytes, *, timeout: float = 10.0) -> tuple[bytes, float]:
    """Send ``data`` on a new connection and read until the server closes it: (what came back, seconds)."""
    import socket

    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        try:
            sock.sendall(data)
        except OSError:  # the server may close before the last bytes are sent
            pass
        answer = b""
        while True:
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            answer += chunk
    return answer, time.monotonic() - start


@pytest.mark.parametrize("parser", ["httptools", "h11"])
def test_an_upgrade_offer_is_answered_as_http_1_1_or_refused_naming_it_where_its_body_is_lost(
    tiny_model_path, simulated_sweep, parser
):
    """`curl --http2` to http:// offers h2c. h11 ignores the offer; httptools (llhttp) takes the bytes after
    the head for the offered protocol, and the request was answered 400 "the body ended after 0 of N
    bytes": now a 400 that names the offer and the way round it. Neither logs uvicorn's advice to install a
    WebSocket library, and a bodyless offer is answered as any request."""
    args = ("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0")
    with _running(*args, env={"LASERNET_HTTP_PARSER": parser}) as (process, log, http_port, _):
        _wait_ready(f"http://127.0.0.1:{http_port}")
        offer = b"Connection: Upgrade, HTTP2-Settings\r\nUpgrade: h2c\r\n" + b"HTTP2-Settings: AAMAAABk\r\n"
        data = simulated_sweep.points.astype("<f4").tobytes()
        post = (
            b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            + offer
            + b"Content-Length: %d\r\n\r\n" % len(data)
            + data
        )
        answer, _ = _exchange(http_port, post)
        if parser == "httptools":
            assert answer.startswith(b"HTTP/1.1 400 "), answer[:300]
            assert b"offers to upgrade the connection (Upgrade: h2c)" in answer and b"--http1.1" in answer
            assert b"LASERNET_HTTP_PARSER=h11" in answer and b"0 of" not in answer
        else:
            assert answer.startswith(b"HTTP/1.1 200 ") and b'"detections"' in answer, answer[:300]
        with socket.create_connection(("127.0.0.1", http_port), timeout=10) as sock:
            sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n" + offer + b"\r\n")
            assert _read_response(sock).startswith(b"HTTP/1.1 200 ")
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    text = "".join(log)
    assert "Unsupported upgrade request (Upgrade: h2c): answered as HTTP/1.1" in text
    assert "WebSocket" not in text


@pytest.mark.parametrize("parser", ["httptools", "h11"])
def test_a_request_head_too_long_or_too_slow_is_refused_and_the_server_goes_on(
    tiny_model_path, simulated_sweep, parser
):
    """httptools kept a header line of any length in memory (BENCHMARKS.md "REST request heads"),
    and waited for a head however slowly it came (so did h11). Now a head beyond http_max_head_bytes is
    431 (h11: its own 400), one slower than http_head_timeout_s 408, an idle connection is closed; a body
    of any size under max_body_bytes is not a head, and the server goes on serving."""
    env = {"LASERNET_HTTP_MAX_HEAD_BYTES": "4096", "LASERNET_HTTP_HEAD_TIMEOUT_S": "1"}
    args = ("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0")
    with _running(*args, env={**env, "LASERNET_HTTP_PARSER": parser}) as (process, log, http_port, _):
        base = f"http://127.0.0.1:{http_port}"
        _wait_ready(base)
        head = b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\nX-Big: "
        answer, _ = _exchange(http_port, head + b"a" * (1 << 20) + b"\r\n\r\n")
        refusal = b"HTTP/1.1 431 " if parser == "httptools" else b"HTTP/1.1 400 "
        assert answer.startswith(refusal), answer[:200]
        if parser == "httptools":
            assert b"exceed 4096 bytes" in answer
        # a chunked body's trailer fields are headers too, kept in memory however long (httptools):
        # bounded as a head is (h11 bounds them itself)
        chunked = (
            b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n10\r\n" + bytes(16) + b"\r\n0\r\nX-Trailer: "
        )
        answer, seconds = _exchange(http_port, chunked + b"a" * (1 << 20) + b"\r\n\r\n")
        if parser == "httptools":
            assert answer.startswith(b"HTTP/1.1 431 ") and b"trailer fields exceed 4096 bytes" in answer
        assert seconds < 5, answer[:200]
        answer, seconds = _exchange(http_port, head)  # and then nothing
        assert answer.startswith(b"HTTP/1.1 408 ") and b"within 1 s" in answer and seconds < 5
        # a connection may take the timeout to begin its first head, which then has the timeout from its
        # first byte (it was timed from the connection's start: 408 here)
        with socket.create_connection(("127.0.0.1", http_port), timeout=10) as sock:
            time.sleep(0.6)
            sock.sendall(head)
            time.sleep(0.6)
            sock.sendall(b"x\r\n\r\n")
            answer = _read_response(sock)
            assert answer.startswith(b"HTTP/1.1 200 "), answer[:200]
        answer, seconds = _exchange(http_port, b"")
        assert answer == b"" and seconds < 5
        # a keep-alive connection's second head, begun after the first answer, is timed as well
        with socket.create_connection(("127.0.0.1", http_port), timeout=10) as sock:
            sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
            first = _read_response(sock)
            assert first.startswith(b"HTTP/1.1 200 "), first[:200]
            start = time.monotonic()
            sock.sendall(head)
            rest = b"".join(iter(lambda: sock.recv(65536), b""))
            assert rest.startswith(b"HTTP/1.1 408 ") and time.monotonic() - start < 5, rest[:200]
        # and so is a stray CRLF after an answer, which httptools skips without beginning a message: the
        # connection was held open for good (uvicorn's keep-alive timer stops on any byte)
        with socket.create_connection(("127.0.0.1", http_port), timeout=10) as sock:
            sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
            assert _read_response(sock).startswith(b"HTTP/1.1 200 ")
            start = time.monotonic()
            sock.sendall(b"\r\n")
            rest = b"".join(iter(lambda: sock.recv(65536), b""))
            assert time.monotonic() - start < 5, rest[:200]
        # two requests on one connection, the second's head as long as the limit allows; then a sweep of
        # megabytes, far past the head limit
        with httpx.Client(base_url=base, timeout=30) as client:
            assert client.get("/v2/health/live").status_code == 200
            assert client.get("/v2/health/live", headers={"x-pad": "p" * 3000}).status_code == 200
            data = simulated_sweep.points.astype("<f4").tobytes()
            assert len(data) > 100 * 4096
            rest = client.post(
                "/v1/detect", content=data, headers={"content-type": "application/octet-stream"}
            )
            assert rest.status_code == 200, rest.text
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    text = "".join(log)
    assert "Traceback" not in text
    assert "refused 127.0.0.1:" in text and "(408)" in text
    if parser == "httptools":
        assert "(431)" in text


@pytest.mark.parametrize("setting", ["auto", "h11"])
def test_serve_runs_on_h11_where_httptools_does_not_import(tiny_model_path, tmp_path, setting):
    """The settings promise h11 where httptools is not there (a build without the C parser): service
    imported uvicorn's httptools protocol whatever the setting, and serve stopped with a traceback."""
    hidden = tmp_path / "hidden" / "httptools"
    hidden.mkdir(parents=True)
    (hidden / "__init__.py").write_text(
        'raise ImportError("no httptools on this machine (the test hides it)")\n'
    )
    path = os.pathsep.join([str(hidden.parent), os.environ.get("PYTHONPATH", "")])
    env = {"PYTHONPATH": path, "LASERNET_HTTP_PARSER": setting}
    args = ("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0")
    with _running(*args, env=env) as (process, log, http_port, _):
        _wait_ready(f"http://127.0.0.1:{http_port}")
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    assert "(HTTP parser h11," in "".join(log)


@pytest.mark.parametrize("parser", ["httptools", "h11"])
def test_garbage_requests_are_answered_400_and_logged_within_the_budget(tiny_model_path, parser):
    """uvicorn logs a WARNING for every request line it cannot parse: a scanner sending garbage wrote one
    line per request. They share the REST refusals' budget (20 a minute), name the peer, and the server
    goes on serving."""
    args = ("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0")
    with _running(*args, env={"LASERNET_HTTP_PARSER": parser}) as (process, log, http_port, _):
        base = f"http://127.0.0.1:{http_port}"
        _wait_ready(base)
        for _ in range(60):
            answer, _ = _exchange(http_port, b"\x16\x03\x01 not HTTP at all\r\n\r\n")
            assert answer.startswith(b"HTTP/1.1 400 "), answer[:200]
        assert httpx.get(f"{base}/v2/health/live", timeout=10).status_code == 200
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    lines = [line for line in log if "Invalid HTTP request received" in line]
    assert 1 <= len(lines) <= 20, "".join(log)
    assert all("(from 127.0.0.1:" in line for line in lines), lines[0]


@pytest.mark.parametrize("host", ["::1", "[::1]"])
def test_the_listening_line_brackets_an_ipv6_host(tiny_model_path, host):
    """``http://::1:8000`` is no URL and ``::1:50051`` no gRPC target: the line a user copies from. The
    host written as in a URL serves too (gRPC bound "[::1]", uvicorn could not resolve it: exit 2)."""
    import socket

    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback on this machine")
    process = _serve("--model", str(tiny_model_path), "--host", host, "--http-port", "0", "--grpc-port", "0")
    try:
        deadline, line = time.monotonic() + 30, ""
        while "listening:" not in line and time.monotonic() < deadline and process.poll() is None:
            line = process.stdout.readline()  # type: ignore[union-attr]
        found = re.search(r"listening: REST http://\[::1\]:(\d+)  gRPC \[::1\]:(\d+)", line)
        assert found, line
        assert httpx.get(f"http://[::1]:{found.group(1)}/v2/health/live", timeout=5).status_code == 200
    finally:
        process.terminate()
        process.wait(timeout=30)


def test_the_request_summary_comes_without_a_next_request_and_at_the_stop(tiny_model_path):
    """A burst followed by silence is reported within the interval (it waited for the next request,
    possibly hours), and what was answered after the last line is reported when serve stops."""
    env = {"LASERNET_REQUEST_SUMMARY_S": "1"}
    with _running(
        "--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0", env=env
    ) as running:
        process, log, http_port, _ = running
        base = f"http://127.0.0.1:{http_port}"
        _wait_ready(base)

        def summaries() -> list[str]:
            return [line for line in log if "answered in the last" in line]

        def refused() -> None:
            response = httpx.post(f"{base}/v1/detect", content=b"x", headers={"content-type": "text/plain"})
            assert response.status_code == 415

        for _ in range(3):
            refused()
        wait_until(lambda: len(summaries()) == 1, "the summary line of the burst", timeout=10)
        assert "rest 3 (invalid_argument 3)" in summaries()[0]
        refused()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    assert len(summaries()) == 2 and "rest 1 (invalid_argument 1)" in summaries()[1], summaries()


def test_json_logs_are_one_object_a_line_with_a_traceback_in_one_field(tiny_model_path, tmp_path):
    """--log-format json: every line of a serve's stderr, its own and uvicorn's, is one JSON object (UTC
    time, level, logger, message)."""

    with _running(
        "--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0", "--log-format", "json"
    ) as running:
        process, log, http_port, _ = running
        _wait_ready(f"http://127.0.0.1:{http_port}")
        assert httpx.get(f"http://127.0.0.1:{http_port}/nowhere").status_code == 404
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    records = [json.loads(line) for line in log]  # each line parses alone
    assert {"time", "level", "logger", "message"} <= set(records[0])
    assert all(r["time"].endswith("Z") and r["level"] in ("INFO", "WARNING") for r in records)
    loggers = {r["logger"] for r in records}
    assert {"lasernet.server", "lasernet.engine", "uvicorn.error"} <= loggers, loggers
    assert any(r["message"].startswith("listening: REST http://") for r in records)


@pytest.mark.parametrize("failure", ["missing model", "grpc port taken", "http port taken"])
def test_json_logs_stay_json_when_serve_fails_to_start(tiny_model_path, tmp_path, failure, monkeypatch):
    """The failures a supervisor most needs to parse (no model, a port taken) are JSON lines too: serve's
    own error line, and no text from gRPC core."""

    # unset, as in a container (an in-process CLI test may have set it for this process)
    monkeypatch.delenv("GRPC_VERBOSITY", raising=False)

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        model = str(tmp_path / "none.onnx") if failure == "missing model" else str(tiny_model_path)
        ports = {"--http-port": "0", "--grpc-port": "0"}
        if failure != "missing model":
            ports["--grpc-port" if failure.startswith("grpc") else "--http-port"] = port
        process = _serve(
            "--model", model, "--log-format", "json", *(a for item in ports.items() for a in item)
        )
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    records = [json.loads(line) for line in output.splitlines()]  # nothing but JSON objects
    assert records[-1]["level"] == "ERROR" and records[-1]["logger"].startswith("lasernet."), records[-1]
    expected = {"missing model": "does not exist", "grpc port taken": "cannot listen on"}.get(
        failure, "could not start"
    )
    assert any(expected in r["message"] for r in records), records


@pytest.mark.parametrize(
    ("argv", "env", "fact"),
    [
        (["--log-format", "json", "--http-port", "eighty"], {}, "argument --http-port: invalid int value"),
        (["--log-format=json", "--bogus"], {}, "unrecognized arguments: --bogus"),
        (["--http-port", "eighty"], {"LASERNET_LOG_FORMAT": "json"}, "invalid int value: 'eighty'"),
    ],
)
def test_a_bad_flag_in_json_mode_is_one_json_line(argv, env, fact, monkeypatch, capsys) -> None:
    """argparse printed its usage and error as text, which breaks the one-object-a-line log stream."""
    from service.cli import main

    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert main(["serve", *argv]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    record = json.loads(lines[0])
    assert (
        record["level"] == "ERROR" and record["message"].startswith("serve: ") and fact in record["message"]
    )


def test_the_json_formatter_keeps_a_traceback_in_one_field() -> None:
    import logging

    from service.server import JsonLogFormatter

    try:
        raise ValueError("bad\nthing")
    except ValueError:
        record = logging.LogRecord(
            "lasernet.rest", logging.ERROR, __file__, 1, "failed: %s", ("x",), sys.exc_info()
        )
    line = JsonLogFormatter().format(record)
    assert "\n" not in line
    parsed = json.loads(line)
    assert parsed["message"] == "failed: x" and parsed["level"] == "ERROR"
    assert parsed["exception"].startswith("Traceback") and "ValueError: bad" in parsed["exception"]


@pytest.mark.parametrize("log_format", ["json", "text"])
def test_an_unexpected_error_in_json_mode_is_one_json_line_with_its_traceback(
    tiny_model_path, monkeypatch, capsys, log_format
) -> None:
    """A fault serve does not expect ends it with status 1: in JSON mode as one JSON object holding the
    traceback in one field (a log shipper parses every line), in text mode as Python's own traceback."""

    import service.server
    from service.cli import main

    def run(settings: ServiceSettings) -> int:
        raise RuntimeError("the disk went away\nmid-write")

    monkeypatch.setattr(service.server, "run", run)
    argv = ["serve", "--model", str(tiny_model_path), "--log-format", log_format]
    if log_format == "text":
        with pytest.raises(RuntimeError, match="the disk went away"):
            main(argv)
        return
    assert main(argv) == 1
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1, lines
    record = json.loads(lines[0])
    assert record["level"] == "ERROR" and record["logger"] == "lasernet.cli"
    assert "unexpected error: RuntimeError: the disk went away" in record["message"]
    assert record["exception"].startswith("Traceback") and "in run" in record["exception"]

    def interrupted(settings: ServiceSettings) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(service.server, "run", interrupted)  # Ctrl-C before serve's own handlers are set
    assert main(argv) == 130
    (line,) = capsys.readouterr().err.splitlines()
    assert json.loads(line)["message"] == "serve: interrupted" and json.loads(line)["level"] == "WARNING"


def test_a_thread_that_dies_in_json_mode_logs_one_json_record(monkeypatch, capsys) -> None:
    """In JSON mode a thread's uncaught exception is one JSON record naming the thread (threading's own
    hook would print a multi-line traceback); text mode leaves a hook it finds alone."""
    import logging

    from service.server import configure_logging

    root = logging.getLogger()
    monkeypatch.setattr(root, "handlers", list(root.handlers))  # restored after: configure_logging forces
    monkeypatch.setattr(root, "level", root.level)
    monkeypatch.setattr(threading, "excepthook", threading.excepthook)

    def die() -> None:
        raise ValueError("a bug in a worker")

    configure_logging("info", "json")
    worker = threading.Thread(target=die, name="lasernet-test-worker")
    worker.start()
    worker.join()
    lines = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(lines) == 1, lines
    record = json.loads(lines[0])
    assert record["level"] == "ERROR" and "lasernet-test-worker" in record["message"]
    assert "ValueError: a bug in a worker" in record["exception"]

    def embedders_hook(args: threading.ExceptHookArgs) -> None:
        pass

    threading.excepthook = embedders_hook
    configure_logging("info", "text")
    assert threading.excepthook is embedders_hook


def test_limits_that_refuse_a_max_points_sweep_are_logged_at_start_up(tiny_model_path):
    # 500000 points: 10 MB with five fields, over the 8 MiB gRPC message limit; and a misspelled setting
    env = {"LASERNET_MAX_POINTS": "500000", "LASERNET_MAX_IN_FLIGH": "2"}
    with _running(
        "--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0", env=env
    ) as running:
        process, log, _, _ = running
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    text = "".join(log)
    assert "settings: grpc_max_message_bytes=8388608 is less than a max_points=500000 sweep" in text
    assert "settings: max_body_bytes" not in text  # 32 MiB holds it
    assert "limits: max_in_flight=4, max_uploads=8, max_points=500000, max_body_bytes=33554432," in text
    assert "LASERNET_MAX_IN_FLIGH is not a setting and is ignored; did you mean LASERNET_MAX_IN_FLIGHT?" in (
        text
    )


def test_misspelled_variables_name_the_setting_meant_and_leave_other_tools_variables_alone():
    environ = {
        "LASERNET_HTTP_PROT": "8001",  # a typo
        "lasernet_max_point": "9",  # case does not matter to the settings, nor here
        "LASERNET_API_KEY": "k",  # the client's variable, not the server's LASERNET_API_KEYS
        "LASERNET_HTTP_PORT": "8000",  # a setting
        "LASERNET_KITTI_DIR": "/data",  # the tests' and benchmarks' own
        "LASERNET_CACHE_DIR": "/cache",
        "LASERNET_MODEL_DIR": "/models",  # the shared prefix does not make it a typo of LASERNET_MODEL
        "OTHER_HTTP_PROT": "1",
        # a setting's name cut short, or a TLS name that is none: the servers ran plaintext, unsaid
        "LASERNET_TLS_CERT": "/tls/cert.pem",
        "LASERNET_GRPC_CLIENT_CA": "/tls/ca.pem",
        "LASERNET_TLS_ENABLED": "true",
    }
    assert misspelled_variables(environ) == [
        "LASERNET_API_KEY is not a setting and is ignored; did you mean LASERNET_API_KEYS?",
        "LASERNET_GRPC_CLIENT_CA is not a setting and is ignored; did you mean LASERNET_GRPC_CLIENT_CA_FILE?",
        "LASERNET_HTTP_PROT is not a setting and is ignored; did you mean LASERNET_HTTP_PORT?",
        "LASERNET_TLS_CERT is not a setting and is ignored; did you mean LASERNET_TLS_CERT_FILE?",
        "LASERNET_TLS_ENABLED is not a setting and is ignored: TLS is on with LASERNET_TLS_CERT_FILE and "
        "LASERNET_TLS_KEY_FILE",
        "lasernet_max_point is not a setting and is ignored; did you mean LASERNET_MAX_POINTS?",
    ]
    assert misspelled_variables({}) == []


def test_serve_runs_the_model_file_it_checked(tiny_model_path, monkeypatch):
    """Without --model, serve checks the default model file and hands that path to the servers, so the
    engine loads the file that was checked (it does not look for the default a second time)."""
    import service.detector
    import service.server
    from service.cli import main

    looked = []

    def default_model_path() -> Path:  # a default that would change between two looks
        looked.append(None)
        return tiny_model_path if len(looked) == 1 else tiny_model_path.with_name("elsewhere.onnx")

    served = []
    monkeypatch.setattr(service.detector, "default_model_path", default_model_path)
    monkeypatch.setattr(service.server, "run", lambda settings: served.append(settings) or 0)
    monkeypatch.delenv("LASERNET_MODEL", raising=False)
    assert main(["serve"]) == 0
    assert served[0].model == tiny_model_path and len(looked) == 1


def test_serve_flip_average_flag_sets_the_setting(tiny_model_path, monkeypatch):
    """--flip-average turns flip averaging on; without it the environment (or the default, off) decides."""
    import service.server
    from service.cli import main

    served = []
    monkeypatch.setattr(service.server, "run", lambda settings: served.append(settings) or 0)
    monkeypatch.delenv("LASERNET_FLIP_AVERAGE", raising=False)
    assert main(["serve", "--model", str(tiny_model_path)]) == 0
    assert main(["serve", "--model", str(tiny_model_path), "--flip-average"]) == 0
    monkeypatch.setenv("LASERNET_FLIP_AVERAGE", "1")
    assert main(["serve", "--model", str(tiny_model_path)]) == 0
    assert [s.flip_average for s in served] == [False, True, True]
    monkeypatch.delenv("LASERNET_SURROUND", raising=False)
    assert main(["serve", "--model", str(tiny_model_path), "--surround"]) == 0
    assert served[-1].surround and not served[0].surround


def test_sigterm_while_the_model_loads_exits_0_not_aborted():
    """The shipped model takes a moment to load: a SIGTERM right after the servers listen lands while
    onnxruntime builds its session, and an interpreter that exited under it aborted (status -6)."""
    for _ in range(3):
        with _running("--http-port", "0", "--grpc-port", "0") as running:
            process, log, _, _ = running
            process.send_signal(signal.SIGTERM)
            status = process.wait(timeout=60)
        text = "".join(log)
        assert status == 0, text
        assert "terminate called" not in text and "Traceback" not in text, text


def test_limit_warnings_name_each_transport_that_refuses_a_max_points_sweep():
    assert ServiceSettings().limit_warnings() == []
    both = ServiceSettings(max_points=10_000, grpc_max_message_bytes=150_000, max_body_bytes=150_000)
    assert [w.split("=")[0] for w in both.limit_warnings()] == ["grpc_max_message_bytes", "max_body_bytes"]
    assert ServiceSettings(max_points=10_000, grpc_max_message_bytes=201_000).limit_warnings() == []


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (None, "does not exist"),
        ("dir", "is a directory"),
        ("link", "is a broken link"),
        ("pipe", "is not a regular file"),
        (b"this is not an onnx file", "not a loadable ONNX model"),
    ],
)
def test_a_bad_model_ends_serve_with_a_clear_message_and_status_2(tmp_path, content, reason):
    model = tmp_path / "model.onnx"
    if content == "dir":
        model.mkdir()
    elif content == "link":
        model.symlink_to(tmp_path / "gone.onnx")
    elif content == "pipe":
        os.mkfifo(model)  # a restarted load could not read it again
    elif content is not None:
        model.write_bytes(content)
    process = _serve("--model", str(model), "--http-port", "0", "--grpc-port", "0")
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    assert reason in output and "cannot serve" in output
    assert "Traceback" not in output
    if not isinstance(content, bytes):  # refused before anything binds: the one line is all there is
        assert "listening" not in output and len(output.strip().splitlines()) == 1, output


def test_serve_postprocess_flags_and_a_bad_override(tiny_model_path, monkeypatch):
    """--postprocess items reach the settings as the items given (quoting kept); an override the model cannot
    take ends serve with one clear line and status 2, not a traceback."""
    import service.server
    from service.cli import main

    served = []
    monkeypatch.setattr(service.server, "run", lambda settings: served.append(settings) or 0)
    monkeypatch.delenv("LASERNET_POSTPROCESS", raising=False)
    items = ["class_thresholds=[0.2, 0.15, 0.15]", "nms=fixed"]
    assert main(["serve", "--model", str(tiny_model_path), *(f"--postprocess={i}" for i in items)]) == 0
    assert main(["serve", "--model", str(tiny_model_path)]) == 0
    assert [s.postprocess_overrides() for s in served] == [tuple(items), ()]

    process = _serve(
        "--model",
        str(tiny_model_path),
        "--http-port",
        "0",
        "--grpc-port",
        "0",
        "--postprocess",
        "bin_siz=0.5",
    )
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    assert "unknown post-processing field 'bin_siz'" in output and "Traceback" not in output, output


def test_the_ready_line_says_how_the_model_runs(tiny_model_path):
    """An operator who changed how the model runs (flip averaging, post-processing items) reads it in the
    ready line, with the score floors in effect; a plain serve's ready line has none of it."""
    items = ("class_min_scores=[0.5,0,1.25]", "nms=fixed")
    flags = ["--flip-average", "--surround", *(f"--postprocess={item}" for item in items)]
    lines = {}
    for name, extra in (("changed", flags), ("plain", [])):
        args = ("--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0", *extra)
        with _running(*args) as (process, log, http_port, _):
            _wait_ready(f"http://127.0.0.1:{http_port}")
            wait_until(lambda: any("ready: model" in line for line in log), "the ready line")
            lines[name] = next(line for line in log if "ready: model" in line)
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
    changed = lines["changed"]
    assert "; flip averaging on; surround on" in changed
    assert "; post-processing overrides class_min_scores=[0.5,0,1.25] nms=fixed" in changed
    assert changed.rstrip().endswith("; score floors vehicle 0.5, bike 1.25"), changed  # 0 is no floor
    assert ";" not in lines["plain"], lines["plain"]


def test_a_model_for_another_runtime_version_is_refused_with_the_reason(tiny_model_path, tmp_path):
    import onnx

    graph = onnx.load(str(tiny_model_path))
    for prop in graph.metadata_props:
        if prop.key == "lasernet.format_version":
            prop.value = "99"
    model = tmp_path / "future.onnx"
    onnx.save(graph, str(model))
    process = _serve("--model", str(model), "--http-port", "0", "--grpc-port", "0")
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    assert "unknown model format version 99" in output and "cannot serve" in output
    assert "Traceback" not in output


def test_a_model_that_loads_but_cannot_run_its_image_ends_serve_with_status_2(tiny_model_path, tmp_path):
    # The graph is sound, but the image width its metadata declares does not halve evenly through the
    # network: onnxruntime fails at the warm-up run, not at load, and serve must still end, not idle
    # not-ready.
    model = tmp_path / "odd-width.onnx"
    model.write_bytes(with_image_width(tiny_model_path, 513))
    process = _serve("--model", str(model), "--http-port", "0", "--grpc-port", "0")
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    assert "warm-up run on a 64×513 image failed" in output and "cannot serve" in output
    assert "Traceback" not in output


def test_tls_on_both_servers_with_api_keys_refused_requests_are_logged_without_secrets(
    tiny_model_path, simulated_sweep, tmp_path
):
    from service.protos import detector_pb2, detector_pb2_grpc
    from tests.service.grpc_helpers import make_certificates

    certs = make_certificates(tmp_path)
    key, wrong = "k3y-0f-the-fleet-7f3a", "n0t-the-k3y-1b2c"
    env = {
        "LASERNET_TLS_CERT_FILE": str(certs.server_cert),
        "LASERNET_TLS_KEY_FILE": str(certs.server_key),
        "LASERNET_API_KEYS": key,
        # The other tests serve with the defaults (httptools and uvloop, installed with the serve extras).
        "LASERNET_HTTP_PARSER": "h11",
        "LASERNET_EVENT_LOOP": "asyncio",
        "LASERNET_MALLOC_TUNING": "false",
    }
    with _running(
        "--model", str(tiny_model_path), "--http-port", "0", "--grpc-port", "0", env=env
    ) as running:
        process, log, http_port, grpc_port = running
        assert "REST https://" in "".join(log)
        assert "(HTTP parser h11, event loop asyncio)" in "".join(log)
        assert "malloc tuning off (LASERNET_MALLOC_TUNING=false)" in "".join(log)
        base = f"https://127.0.0.1:{http_port}"
        ca = ssl.create_default_context(cafile=str(certs.ca))
        _wait_ready(base, verify=ca)  # health needs no key
        with pytest.raises(httpx.ConnectError):  # TLS really is on: an unknown CA fails the handshake
            httpx.get(f"{base}/v2/health/live", timeout=5)
        data = simulated_sweep.points.astype("<f4").tobytes()
        octet = {"content-type": "application/octet-stream"}

        def post(headers: dict[str, str]) -> httpx.Response:
            return httpx.post(f"{base}/v1/detect", content=data, headers=headers, timeout=30, verify=ca)

        # a forged X-Forwarded-For (uvicorn trusts it from loopback by default) must not name the peer
        for headers in ({}, {"authorization": f"Bearer {wrong}", "x-forwarded-for": "203.0.113.9"}):
            refused = post({**octet, **headers})
            assert refused.status_code == 401, refused.text
            assert wrong not in refused.text and key not in refused.text
        assert post({**octet, "authorization": f"Bearer {key}"}).status_code == 200
        # TLS in the settings: the health check asks over https (plain http would fail the check).
        health = _health({**env, "LASERNET_HTTP_PORT": str(http_port)})
        assert health.returncode == 0, health.stderr
        assert _health({"LASERNET_HTTP_PORT": str(http_port)}).returncode == 1

        credentials = grpc.ssl_channel_credentials(root_certificates=certs.ca.read_bytes())
        with grpc.secure_channel(f"127.0.0.1:{grpc_port}", credentials) as channel:
            stub = detector_pb2_grpc.DetectorStub(channel)
            request = detector_pb2.DetectRequest(frame_id="000000", points=data)
            with pytest.raises(grpc.RpcError) as info:
                stub.Detect(request, timeout=30, metadata=(("authorization", f"Bearer {wrong}"),))
            assert info.value.code() is grpc.StatusCode.UNAUTHENTICATED
            assert wrong not in (info.value.details() or "")
            answer = stub.Detect(request, timeout=30, metadata=(("authorization", f"Bearer {key}"),))
            assert answer.frame_id == "000000"
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, "".join(log)
    text = "".join(log)
    assert "authentication on: 1 API key(s) accepted" in text, text
    assert "refused POST /v1/detect from 127.0.0.1" in text and "missing API key" in text, text
    assert text.count("invalid API key") == 2 and "refused Detect from ipv4:127.0.0.1" in text, text
    assert key not in text and wrong not in text
    assert "203.0.113.9" not in text, text


@pytest.mark.parametrize("log_format", ["text", "json"])
@pytest.mark.parametrize("which", ["--http-port", "--grpc-port"])
def test_a_port_already_taken_ends_serve_with_one_line_and_status_2(tiny_model_path, which, log_format):
    """The line says why (gRPC's own said "Failed to bind", its reason only in gRPC core's log, which
    JSON logs silence)."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        ports = {"--http-port": "0", "--grpc-port": "0", which: port}
        args = ("--model", str(tiny_model_path), "--log-format", log_format)
        process = _serve(*args, *(a for item in ports.items() for a in item))
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    said = {
        "--http-port": "the REST server could not start on",
        "--grpc-port": "the gRPC server cannot listen on",
    }
    assert f"{said[which]} 127.0.0.1:{port}: Address already in use" in output, output
    assert "Traceback" not in output, output


def test_bad_settings_from_the_environment_exit_2_naming_the_variable(tmp_path):
    process = _serve(env={"LASERNET_MAX_IN_FLIGHT": "zero"})
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 2
    assert "LASERNET_MAX_IN_FLIGHT" in output and "Traceback" not in output


class _GatedEngine(DetectionEngine):
    """An engine whose detections wait for a gate: holds work in flight while the test shuts down."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()
        self.entered = threading.Event()

    def detect(self, *args, **kwargs):
        self.entered.set()
        assert self.gate.wait(30)
        return super().detect(*args, **kwargs)


def _wait_started(service, engine, runner: threading.Thread, timeout_s: float = 60.0) -> None:
    """Until the service listens and its model is loaded; fails (never hangs) when it stops or takes long."""
    deadline = time.monotonic() + timeout_s
    while service.http_port is None or not engine.ready:
        assert runner.is_alive(), "the service stopped before it was ready"
        assert time.monotonic() < deadline, f"the service was not ready within {timeout_s:g} s"
        time.sleep(0.01)


@contextlib.contextmanager
def _gated_service(model: Path, grace_s: float):
    """A ServiceProcess over a _GatedEngine running on a thread, listening and loaded:
    (service, engine, runner thread, [run()'s status once it returns]). On the way out the gate opens and
    a service the test left running is stopped."""
    from service.server import ServiceProcess

    settings = ServiceSettings(model=model, http_port=0, grpc_port=0, shutdown_grace_s=grace_s)
    engine = _GatedEngine(settings)
    service = ServiceProcess(settings, engine=engine)
    status: list[int] = []
    runner = threading.Thread(target=lambda: status.append(service.run()))
    runner.start()
    try:
        _wait_started(service, engine, runner)
        yield service, engine, runner, status
    finally:
        engine.gate.set()
        if runner.is_alive():
            service.shutdown()
            runner.join(30)


def test_shutdown_turns_readiness_false_lets_in_flight_finish_and_refuses_new(
    tiny_model_path, simulated_sweep
):
    with _gated_service(tiny_model_path, 20) as (service, engine, runner, status):
        base = f"http://127.0.0.1:{service.http_port}"
        data = simulated_sweep.points.astype("<f4").tobytes()
        in_flight: list[httpx.Response] = []
        client = threading.Thread(
            target=lambda: in_flight.append(httpx.post(f"{base}/v1/detect", content=data, timeout=30))
        )
        client.start()
        assert engine.entered.wait(10)
        with httpx.Client(base_url=base, timeout=10) as other:  # an open keep-alive connection
            assert other.get("/v2/health/ready").status_code == 200
            service.shutdown()
            deadline = time.monotonic() + 5
            while other.get("/v2/health/ready").status_code != 503:
                assert time.monotonic() < deadline, "readiness never turned false"
                time.sleep(0.01)
            refused = other.post("/v1/detect", content=data)
            assert refused.status_code == 503 and "shutting down" in refused.text
        assert runner.is_alive(), "the process stopped while a detection was in flight"
        engine.gate.set()
        client.join(30)
        assert in_flight and in_flight[0].status_code == 200, in_flight
        runner.join(30)
        assert status == [0]


def test_a_request_whose_body_is_arriving_at_the_stop_is_answered(tiny_model_path, simulated_sweep):
    """The body began before the drain: it is work taken in, as a running detection is (it was a 503
    once the whole sweep had arrived, the upload wasted)."""
    with _gated_service(tiny_model_path, 20) as (service, engine, runner, status):
        engine.gate.set()  # detections run at once: only the upload is held
        data = simulated_sweep.points.astype("<f4").tobytes()
        with socket.create_connection(("127.0.0.1", service.http_port), timeout=30) as sock:
            sock.sendall(
                b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                b"Content-Length: %d\r\n\r\n" % len(data) + data[:1000]
            )
            deadline = time.monotonic() + 10
            while engine.uploading == 0:  # the server holds the upload's slot
                assert time.monotonic() < deadline, "the upload never began"
                time.sleep(0.01)
            service.shutdown()
            while engine.ready:
                time.sleep(0.01)
            time.sleep(0.3)  # the drain is under way, waiting for the upload
            assert runner.is_alive(), "the process stopped while a body was arriving"
            sock.sendall(data[1000:])
            answer = b""
            while b"\r\n\r\n" not in answer:
                chunk = sock.recv(65536)
                assert chunk, answer
                answer += chunk
        assert answer.startswith(b"HTTP/1.1 200 "), answer[:300]
        runner.join(30)
        assert status == [0]


def test_a_grpc_detect_whose_message_is_arriving_at_the_stop_is_answered(tiny_model_path, simulated_sweep):
    """gRPC's counterpart of the REST upload above: a unary Detect that began before the drain and whose
    message is still on its way is work taken in (it was UNAVAILABLE once the message had arrived). The
    test's hand-made call to the Detect path sends its one message when the test says, as a large sweep's
    last bytes arrive late."""
    from service.protos import detector_pb2 as pb
    from tests.service.grpc_helpers import Feeder

    with _gated_service(tiny_model_path, 20) as (service, engine, runner, status):
        engine.gate.set()  # detections run at once: only the message is held
        path = f"/{pb.DESCRIPTOR.services_by_name['Detector'].full_name}/Detect"
        with grpc.insecure_channel(f"127.0.0.1:{service.grpc.port}") as channel:
            detect = channel.stream_unary(
                path,
                request_serializer=pb.DetectRequest.SerializeToString,
                response_deserializer=pb.DetectResponse.FromString,
            )
            message = Feeder()
            call = detect.future(iter(message), timeout=30)
            wait_until(lambda: service.grpc._servicer._rpcs == 1, "the call to begin on the server")
            service.shutdown()
            wait_until(lambda: not engine.ready, "the drain to begin")
            time.sleep(0.3)  # the drain is under way
            assert runner.is_alive(), "the process stopped while a message was arriving"
            data = simulated_sweep.points.astype("<f4").tobytes()
            message.send(pb.DetectRequest(points=data, frame_id="late"))
            message.close()
            answer = call.result(timeout=30)
        assert answer.status == pb.FRAME_STATUS_OK and answer.frame_id == "late"
        runner.join(30)
        assert status == [0]


def test_a_detection_still_running_after_the_grace_does_not_keep_the_process_alive(tiny_model_path, tmp_path):
    """A detection that never ends (a model whose post-processing takes for ever): after the grace the
    process exits, with a line that says so, instead of waiting for the detection's thread."""
    script = tmp_path / "stuck.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import threading, time, httpx
            from service.engine import DetectionEngine
            from service.server import ServiceProcess, leave_if_abandoned
            from service.settings import ServiceSettings

            class Stuck(DetectionEngine):
                def detect(self, sweep, **kwargs):
                    entered.set()
                    threading.Event().wait()  # never returns

            entered = threading.Event()
            settings = ServiceSettings(
                model={str(tiny_model_path)!r}, host="127.0.0.1", http_port=0, grpc_port=0, shutdown_grace_s=1
            )
            service = ServiceProcess(settings, engine=Stuck(settings))
            def client():
                while service.http_port in (None, 0) or not service.engine.ready:
                    time.sleep(0.05)
                points = b"\\0" * 16 * 100
                threading.Thread(target=lambda: httpx.post(f"http://127.0.0.1:{{service.http_port}}/v1/detect",
                                                           content=points, timeout=60), daemon=True).start()
                entered.wait(30)
                service.shutdown()
            threading.Thread(target=client, daemon=True).start()
            raise SystemExit(leave_if_abandoned(service, service.run()))
            """
        )
    )
    start = time.monotonic()
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stderr
    assert "detections were still running after the stop's grace; exiting 1 without them" in result.stderr
    assert time.monotonic() - start < 30


def test_an_embedded_service_returns_from_run_with_a_detection_past_the_grace(
    tiny_model_path, simulated_sweep
):
    """Only `lasernet serve` ends the process for a detection past the grace: code that embeds a
    ServiceProcess (this test) gets run()'s status back, with ``abandoned`` saying what happened."""
    with _gated_service(tiny_model_path, 1) as (service, engine, runner, status):
        data = simulated_sweep.points.astype("<f4").tobytes()
        base = f"http://127.0.0.1:{service.http_port}"
        answers: list[httpx.Response] = []
        client = threading.Thread(
            target=lambda: answers.append(httpx.post(f"{base}/v1/detect", content=data, timeout=30)),
            daemon=True,
        )
        client.start()
        assert engine.entered.wait(10)
        service.shutdown()
        runner.join(20)
        assert not runner.is_alive() and status == [0] and service.abandoned
        # the request cut by the stop is told to go elsewhere (uvicorn's cancel answered 500 with a
        # traceback), and counted so
        client.join(10)
        assert [a.status_code for a in answers] == [503]
        assert answers[0].json()["error"]["type"] == "unavailable" and "Retry-After" in answers[0].headers
        counts = {
            outcome: engine.metrics.registry.get_sample_value(
                "lasernet_requests_total", {"transport": "rest", "method": "detect", "outcome": outcome}
            )
            for outcome in ("unavailable", "internal")
        }
        assert counts == {"unavailable": 1.0, "internal": None}


def test_a_second_interrupt_leaves_a_running_rest_detection_behind_without_a_traceback(
    tiny_model_path, simulated_sweep, caplog
):
    """A second Ctrl-C stops at once: uvicorn's cancel of the REST request gave its slot back while its
    thread ran on, so nothing said the process had work left, and serve's exit waited for the detection
    (and logged the cancelled lifespan's traceback at ERROR)."""
    import logging
    import signal as signals

    caplog.set_level(logging.INFO)
    with _gated_service(tiny_model_path, 30) as (service, engine, runner, _):
        data = simulated_sweep.points.astype("<f4").tobytes()
        base = f"http://127.0.0.1:{service.http_port}"
        threading.Thread(
            target=lambda: httpx.post(f"{base}/v1/detect", content=data, timeout=30), daemon=True
        ).start()
        assert engine.entered.wait(10)
        start = time.monotonic()
        service._on_signal(signals.SIGINT)
        service._on_signal(signals.SIGINT)
        runner.join(10)
        assert not runner.is_alive() and time.monotonic() - start < 5
        assert service.abandoned  # lasernet serve ends the process (leave_if_abandoned): exit 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]


def test_shutdown_takes_one_grace_period_even_with_an_upload_still_arriving(tiny_model_path, simulated_sweep):
    """A detection holding most of the grace, then an upload that never finishes: the process is gone
    within one grace period (uvicorn's own graceful wait took a second one after the drain's)."""
    grace = 5.0  # the old double grace took ~9.5 s here: far from the bound below on a loaded machine too
    with (
        _gated_service(tiny_model_path, grace) as (service, engine, runner, status),
        socket.socket() as slow,
    ):
        base = f"http://127.0.0.1:{service.http_port}"
        data = simulated_sweep.points.astype("<f4").tobytes()
        threading.Thread(
            target=lambda: httpx.post(f"{base}/v1/detect", content=data, timeout=30), daemon=True
        ).start()
        assert engine.entered.wait(10)
        slow.connect(("127.0.0.1", service.http_port))  # an upload that sends its headers and 1 byte
        slow.sendall(b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n\r\n\x00")
        time.sleep(0.2)
        start = time.monotonic()
        service.shutdown()
        threading.Timer(grace - 0.5, engine.gate.set).start()  # the detection ends just inside the grace
        runner.join(3 * grace)
        took = time.monotonic() - start
        assert not runner.is_alive() and status == [0]
        assert took < grace + 2.0, f"shutdown took {took:.1f} s with a {grace} s grace"


def test_sigterm_during_start_up_ends_serve_at_once(tiny_model_path: Path) -> None:
    """Before the servers take the signals over, SIGTERM ends ``serve`` with 143: as a container's PID 1
    (given no default action by the kernel) it would otherwise be ignored until the SIGKILL."""
    script = textwrap.dedent(
        f"""
        import os, signal, sys, time
        import service.server

        def starting(settings):  # SIGTERM in the middle of the start-up, before any server runs
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(30)
            return 0

        service.server.run = starting
        from service.cli import main
        sys.exit(main(["serve", "--model", {str(tiny_model_path)!r}, "--http-port", "0", "--grpc-port", "0"]))
        """
    )
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert time.monotonic() - start < 20 and "Traceback" not in done.stderr
