"""``lasernet replay`` (service/replay.py) against real gRPC servers on loopback over the tiny model: a
folder of real KITTI sweeps streamed over one StreamDetect stream, the JSON lines and the summary, a
server restart in the middle, no server at all, API keys, and the folder layouts it reads."""

from __future__ import annotations

import io
import json
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest

from service import cli_replay, replay
from service.detector import Detector, DetectorSettings
from service.engine import DetectionEngine
from service.errors import InvalidSweepError
from service.grpc_server import create_grpc_server
from service.sweep import DEFAULT_MAX_POINTS, read_sweep
from tests.service.grpc_helpers import (
    WAIT_S,
    GatedEngine,
    make_certificates,
    reader_waiting_for_room,
    ready_engine,
    serving,
    target,
    unused_port,
    wait_until,
)
from tests.service.test_progress import FakeStream

DETECTION_KEYS = {
    "label", "score", "probability", "center", "z", "size", "heading", "corners", "sigma", "variance",
    "component", "num_points",
}  # fmt: skip


@pytest.fixture(scope="module")
def detector(tiny_model_path: Path) -> Detector:
    return Detector(tiny_model_path, settings=DetectorSettings(warmup=False))


@pytest.fixture(scope="module")
def server(detector: Detector):
    # "queue": at a replay rate above what the server keeps up with, frames wait instead of being dropped.
    with serving(ready_engine(detector, stream_policy="queue")) as running:
        yield running


@pytest.fixture
def drive(tmp_path: Path, kitti_bins: list[Path]) -> Path:
    """A copy of the real KITTI sweeps in the KITTI object layout."""
    root = tmp_path / "kitti"
    (root / "training" / "velodyne").mkdir(parents=True)
    for path in kitti_bins:
        shutil.copy(path, root / "training" / "velodyne" / path.name)
    return root


def read_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def summary_numbers(text: str) -> dict[str, int]:
    found = {}
    for name, pattern in {
        "sent": r"(\d+) frames sent",
        "answered": r"(\d+) answered",
        "ok": r"OK (\d+)",
        "dropped": r"dropped (\d+)",
        "errors": r"errors (\d+)",
        "lost": r"lost (\d+)",
        "reconnects": r"reconnects (\d+)",
        "unreadable": r"unreadable files (\d+)",
    }.items():
        match = re.search(pattern, text)
        assert match, f"the summary lacks {name!r}:\n{text}"
        found[name] = int(match.group(1))
    return found


def test_replays_a_kitti_folder_over_one_stream(
    server, drive: Path, kitti_bins: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out" / "detections.jsonl"
    frames = 2 * len(kitti_bins)
    code = cli_replay.main([str(drive), "--server", target(server), "--rate", "50", "--loop",
                        "--frames", str(frames), "--out", str(out), "--quiet"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = read_lines(out)
    stems = [p.stem for p in kitti_bins]
    assert [line["seq"] for line in lines] == list(range(frames))
    assert [line["frame_id"] for line in lines] == (stems * 2)[:frames]
    assert all(line["status"] == "OK" and line["message"] == "" for line in lines)
    for line, path in zip(lines, kitti_bins * 2, strict=False):
        assert line["source"] == f"training/velodyne/{path.name}"
        assert line["num_points"] == path.stat().st_size // 16
        assert line["latency_ms"] > line["timings"]["total_ms"] > 0
        assert all(d.keys() == DETECTION_KEYS for d in line["detections"])
    assert sum(len(line["detections"]) for line in lines) > 0
    # one stream, one id, which the server's log lines about the stream name
    assert len({line["request_id"] for line in lines}) == 1 and len(lines[0]["request_id"]) == 32
    timestamps = [line["timestamp_ns"] for line in lines]
    assert timestamps == sorted(timestamps) and timestamps[0] > 1.6e18  # the wall clock, ns
    numbers = summary_numbers(captured.out)
    assert numbers == {"sent": frames, "answered": frames, "ok": frames, "dropped": 0, "errors": 0,
                       "lost": 0, "reconnects": 0, "unreadable": 0}  # fmt: skip
    latency = re.search(r"p50 ([\d.]+) ms\s+p90 ([\d.]+) ms\s+p99 ([\d.]+) ms", captured.out)
    assert latency, captured.out
    p50, p90, p99 = map(float, latency.groups())
    measured = sorted(line["latency_ms"] for line in lines)
    # the summary prints one decimal: 84.081 ms at the top shows as 84.1
    assert round(measured[0], 1) <= p50 <= p90 <= p99 <= round(measured[-1], 1)
    assert captured.err == ""  # --quiet


def test_replay_reconnects_after_a_server_restart_and_reports_lost_frames(
    detector: Detector, drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "restart.jsonl"
    frames = 30
    # A frame held in its detection when the server stops is in flight for sure: the server can neither
    # answer it nor refuse the stream by its own word (which returns the frames it left undetected to be
    # sent again, not lost), and gRPC's stop ends the call. A server merely behind at 100 Hz sometimes
    # had nothing in flight, or refused first.
    held = ready_engine(detector, GatedEngine, stream_policy="queue")
    held.gate.set()
    first = create_grpc_server(held, address="127.0.0.1:0")
    first.start()
    port = first.port
    codes: list[int] = []
    argv = [str(drive), "--server", f"127.0.0.1:{port}", "--rate", "100", "--loop", "--frames", str(frames),
            "--out", str(out), "--quiet"]  # fmt: skip
    thread = threading.Thread(target=lambda: codes.append(cli_replay.main(argv)))
    thread.start()
    second = None
    try:
        wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) >= 5, "the first answers")
        held.gate.clear()  # the next detection waits at the gate
        wait_until(lambda: held.in_flight == 1, "a frame to be held in its detection")
        time.sleep(0.2)  # past the detection that may have passed the gate as it closed
        wait_until(lambda: held.in_flight == 1, "a frame to be held in its detection")
        assert len(out.read_text().splitlines()) < frames  # frames are still to come after the restart
        first.stop(0).wait(WAIT_S)
        held.gate.set()  # the held detection returns to a server that has stopped
        second = create_grpc_server(
            ready_engine(detector, stream_policy="queue"), address=f"127.0.0.1:{port}"
        )
        second.start()
        thread.join(WAIT_S * 3)
        assert not thread.is_alive(), "the replay did not finish after the restart"
    finally:
        held.gate.set()
        first.stop(0)
        if second is not None:
            second.stop(0).wait(WAIT_S)
        thread.join(WAIT_S)
    captured = capsys.readouterr()
    assert codes == [0], captured.err
    lines = read_lines(out)
    # Every frame has exactly one line, in order: answered by either server, or lost in the break.
    assert [line["seq"] for line in lines] == list(range(frames))
    statuses = [line["status"] for line in lines]
    assert set(statuses) == {"OK", "LOST"}
    lost = [i for i, s in enumerate(statuses) if s == "LOST"]
    assert lost == list(range(lost[0], lost[-1] + 1))  # the frames in flight when it broke, together
    assert statuses[0] == "OK" and statuses[-1] == "OK"  # answered before and after the restart
    assert all("stream broke" in lines[i]["message"] and lines[i]["latency_ms"] is None for i in lost)
    # the broken stream's id, which the server's lines about those frames name
    assert all(len(lines[i]["request_id"]) == 32 for i in lost)
    numbers = summary_numbers(captured.out)
    assert numbers["reconnects"] == 1
    assert numbers["lost"] == len(lost) and numbers["sent"] == frames
    assert numbers["ok"] == frames - len(lost)


def _drive_of(tmp_path: Path, sweeps: list[np.ndarray]) -> Path:
    """A KITTI-layout folder of the given float32[N, 4] sweeps, 000000.bin onwards."""
    root = tmp_path / "drive"
    (root / "training" / "velodyne").mkdir(parents=True)
    for i, points in enumerate(sweeps):
        np.asarray(points, dtype="<f4").tofile(root / "training" / "velodyne" / f"{i:06d}.bin")
    return root


def _kitti_points(kitti_bins: list[Path]) -> np.ndarray:
    return np.fromfile(kitti_bins[0], dtype="<f4").reshape(-1, 4)


def _replay_in_thread(config: replay.ReplayConfig) -> tuple[threading.Thread, dict]:
    result: dict = {}

    def run() -> None:
        try:
            result["summary"] = replay.run_replay(config, stderr=io.StringIO())
        except Exception as exc:  # the test reads it
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, result


def _replay_across_a_restart(
    first_engine: DetectionEngine,
    second_engine: DetectionEngine,
    drive: Path,
    out: Path,
    *,
    then: Callable[[], None],
    after_stop: Callable[[], None] = lambda: None,
) -> dict:
    """Replay ``drive`` (unpaced) to a server on ``first_engine``; once ``then`` returns, stop that server
    (no grace), run ``after_stop`` and start one on ``second_engine`` at the same port; the replay's
    result (``summary`` or ``error``) once it has finished."""
    first = create_grpc_server(first_engine, address="127.0.0.1:0")
    first.start()
    port = first.port
    config = replay.ReplayConfig(
        directory=drive, target=f"127.0.0.1:{port}", out=out, rate_hz=None, quiet=True,
        reconnect_timeout_s=WAIT_S,
    )  # fmt: skip
    thread, result = _replay_in_thread(config)
    second = None
    try:
        then()
        first.stop(0).wait(WAIT_S)
        after_stop()
        second = create_grpc_server(second_engine, address=f"127.0.0.1:{port}")
        second.start()
        thread.join(WAIT_S)
        assert not thread.is_alive(), "the replay did not finish after the restart"
    finally:
        if isinstance(first_engine, GatedEngine):
            first_engine.gate.set()
        first.stop(0)
        if second is not None:
            second.stop(0).wait(WAIT_S)
    return result


def test_a_drain_that_answers_every_frame_ends_the_replay_without_a_reconnect(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A drain catches the server's reader holding the last frame, before it has read the client's end:
    the server answers every frame, then ends the stream UNAVAILABLE. Nothing is lost, so the replay
    ends there instead of reconnecting to send nothing (and giving up after its reconnect timeout)."""
    points = _kitti_points(kitti_bins)[::4]
    drive = _drive_of(tmp_path, [points] * 4)
    from service.grpc_server import _StreamQueue

    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=2)
    holding = reader_waiting_for_room(monkeypatch)
    put, woken_by_the_seal = _StreamQueue.put, threading.Event()

    def watched_put(self, request):
        read_on = put(self, request)
        if self.sealed:  # the held frame's put, woken by the drain's seal (it queues the frame)
            woken_by_the_seal.set()
        return read_on

    monkeypatch.setattr(_StreamQueue, "put", watched_put)
    server = create_grpc_server(engine, address="127.0.0.1:0")
    server.start()
    out = tmp_path / "drain.jsonl"
    config = replay.ReplayConfig(
        directory=drive, target=f"127.0.0.1:{server.port}", out=out, rate_hz=None, quiet=True,
        reconnect_timeout_s=WAIT_S,
    )  # fmt: skip
    thread, result = _replay_in_thread(config)
    try:
        engine.wait_entered()  # frame 0 detecting
        waiting = "lasernet_stream_waiting_frames"  # frames 1 and 2, and frame 3 in the reader's hand
        wait_until(lambda: engine.metrics.registry.get_sample_value(waiting) == 3, "frames 1 to 3 to wait")
        assert holding.wait(WAIT_S), "the server's reader never waited for room with frame 3"
        done = server.stop(WAIT_S)
        assert woken_by_the_seal.wait(WAIT_S), "the drain's seal never took in the held frame"
        engine.gate.set()
        thread.join(WAIT_S)
        assert not thread.is_alive(), "the replay went on after every frame was answered"
        assert done.wait(WAIT_S)
    finally:
        engine.gate.set()
        server.stop(0)
    assert "error" not in result, result
    summary = result["summary"]
    assert (summary.answered, summary.ok, summary.lost, summary.reconnects) == (4, 4, 0, 0)
    assert [(line["seq"], line["status"]) for line in read_lines(out)] == [(i, "OK") for i in range(4)]


def test_a_frame_over_the_servers_message_limit_is_not_sent_and_the_stream_goes_on(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path
) -> None:
    """The replay takes the server's message limit (GetModel) as its own, so a sweep the server's gRPC
    would refuse, which ends the stream, is answered "not sent" in its turn and the others go through
    on the same stream."""
    points = _kitti_points(kitti_bins)
    small = points[::4]
    drive = _drive_of(tmp_path, [small, small, points, small, small])
    limit = small.nbytes * 2  # the whole sweep (4× small) is over it
    with serving(ready_engine(detector, stream_policy="queue", grpc_max_message_bytes=limit)) as server:
        out = tmp_path / "limit.jsonl"
        config = replay.ReplayConfig(
            directory=drive, target=target(server), out=out, rate_hz=None, quiet=True, reconnect_timeout_s=2.0
        )
        summary = replay.run_replay(config, stderr=io.StringIO())
    lines = read_lines(out)
    assert [(line["seq"], line["status"]) for line in lines] == [
        (0, "OK"), (1, "OK"), (2, "INVALID_ARGUMENT"), (3, "OK"), (4, "OK")
    ]  # fmt: skip
    assert lines[2]["message"].startswith("not sent:") and str(limit) in lines[2]["message"]
    assert (summary.lost, summary.reconnects) == (0, 0)
    # The summary counts what went to the server: the frame refused here was not sent (it said "5 sent").
    assert (summary.sent, summary.not_sent, summary.lines) == (4, 1, 5)
    assert "4 frames sent, 5 answered" in summary.format() and "not sent 1" in summary.format()


def test_a_server_taking_larger_sweeps_than_the_clients_default_gets_them(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path
) -> None:
    """A server whose operator raised grpc_max_message_bytes (and max_points) past the client's 8 MiB: the
    replay streams to it with its limit, where every sweep over 8 MiB was answered "not sent"."""
    points = _kitti_points(kitti_bins)
    big = np.concatenate([points] * (9 * 2**20 // points.nbytes + 1))
    assert big.nbytes > 9 * 2**20
    drive = _drive_of(tmp_path, [points[::4], big])
    settings = {"grpc_max_message_bytes": 16 * 2**20, "max_points": len(big)}
    with serving(ready_engine(detector, stream_policy="queue", **settings)) as server:
        out = tmp_path / "big.jsonl"
        config = replay.ReplayConfig(
            directory=drive, target=target(server), out=out, rate_hz=None, quiet=True, max_points=len(big)
        )
        replay.run_replay(config, stderr=io.StringIO())
    assert [line["status"] for line in read_lines(out)] == ["OK", "OK"], read_lines(out)


def test_a_server_refusing_a_frame_as_too_large_ends_the_replay_with_the_remedy(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """When the limit could not be read beforehand (an older server) and gRPC on the server refuses a frame
    as too large, that is not an outage to reconnect through: the same frame would break the next
    stream. The replay ends at once saying which limit to change."""
    points = _kitti_points(kitti_bins)
    drive = _drive_of(tmp_path, [points[::4], points])
    monkeypatch.setattr(replay, "_server_message_limit", lambda client, timeout_s: None)
    with serving(ready_engine(detector, grpc_max_message_bytes=points.nbytes // 2)) as server:
        out = tmp_path / "refused.jsonl"
        config = replay.ReplayConfig(
            directory=drive,
            target=target(server),
            out=out,
            rate_hz=None,
            quiet=True,
            reconnect_timeout_s=WAIT_S,
        )
        start = time.monotonic()
        with pytest.raises(replay.ReplayError, match="LASERNET_GRPC_MAX_MESSAGE_BYTES") as raised:
            replay.run_replay(config, stderr=io.StringIO())
        assert time.monotonic() - start < WAIT_S / 2, "it waited for reconnects"
    assert raised.value.summary.reconnects == 0
    assert [line["status"] for line in read_lines(out)][-1] == "LOST"


@pytest.mark.parametrize(
    ("details", "error_type", "reconnect"),
    [
        ("Received message larger than max (1846166 vs. 1000000)", "", False),  # the same frame again
        ("Concurrent RPC limit exceeded!", "", True),  # gRPC's call limit: calls free up
        ("4 detections in flight, the limit (max_in_flight=4)", "overloaded", True),
    ],
)
def test_only_a_message_over_the_size_limit_is_a_resource_exhausted_not_worth_a_reconnect(
    details: str, error_type: str, reconnect: bool
) -> None:
    from service.client import StreamBrokenError

    broken = StreamBrokenError(
        grpc.StatusCode.RESOURCE_EXHAUSTED, details, "host:1", answered=0, unanswered=(), unsent=(),
        error_type=error_type,
    )  # fmt: skip
    assert replay._worth_reconnecting(broken) is reconnect


def test_reconnecting_tells_the_progress_line_what_it_waits_for(tmp_path: Path) -> None:
    from service.client import StreamBrokenError

    told: list[str] = []
    with unused_port() as port:
        config = replay.ReplayConfig(
            directory=tmp_path, target=f"127.0.0.1:{port}", out=tmp_path / "o.jsonl", reconnect_timeout_s=1.0,
            connect_timeout_s=0.3,
        )  # fmt: skip
        broken = StreamBrokenError(
            grpc.StatusCode.UNAVAILABLE, "Socket closed", config.target, answered=3, unanswered=(), unsent=()
        )
        outage = replay._Outage(broken, time.monotonic())
        with pytest.raises(replay.ReplayError, match="could not reconnect within 1 s"):
            replay._reconnect(config, outage, random.Random(0), replay.ReplaySummary(target="t"),
                              threading.Event(), told.append)  # fmt: skip
    assert len(told) >= 3 and all(t.startswith("reconnecting: ") and "giving up after 1 s" in t for t in told)


def test_a_refused_frame_among_lost_ones_keeps_its_place_in_the_output(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path
) -> None:
    """A frame this client refused to send, behind a sent frame that the break leaves unanswered, is
    written in its turn among the LOST lines: every frame one line, in send order."""
    points = _kitti_points(kitti_bins)
    small = points[::4]
    drive = _drive_of(tmp_path, [small, points, small, small])
    limit = small.nbytes * 2
    gated = ready_engine(detector, GatedEngine, stream_policy="queue", grpc_max_message_bytes=limit)
    out = tmp_path / "order.jsonl"

    def frames_in_flight() -> None:  # frame 0 detecting; 1 refused here, 2 and 3 sent behind it
        gated.wait_entered()
        waiting = "lasernet_stream_waiting_frames"
        wait_until(lambda: gated.metrics.registry.get_sample_value(waiting) == 2, "frames 2 and 3 to wait")

    second = ready_engine(detector, grpc_max_message_bytes=limit)
    result = _replay_across_a_restart(
        gated, second, drive, out, then=frames_in_flight, after_stop=gated.gate.set
    )
    assert "error" not in result, result
    assert [(line["seq"], line["status"]) for line in read_lines(out)] == [
        (0, "LOST"), (1, "INVALID_ARGUMENT"), (2, "LOST"), (3, "LOST")
    ]  # fmt: skip


def test_the_frames_a_break_gives_back_go_first_however_many_breaks_come() -> None:
    """Each break wrapped the folder's generator in one more: a --loop logger died of a RecursionError after
    about 980 reconnects. The given-back frames go first, a late read's frame after them, in order."""
    import concurrent.futures

    source = replay._Resumable(iter([("a", 0, None), ("b", 1, None), ("c", 2, None)]))
    assert next(source)[0] == "a"
    for _ in range(5000):  # a break taking one frame back, again and again
        source.resume((("a", 0, None),), None)
        assert next(source)[0] == "a"
    late = concurrent.futures.Future()  # the broken stream's sender was reading "b": it comes after these
    source.resume((("x", 9, None), ("a", 0, None)), late)
    late.set_result(next(source._source))
    assert [frame[0] for frame in source] == ["x", "a", "b", "c"]
    ended = concurrent.futures.Future()
    ended.set_result(None)  # the folder ended during the read: nothing after it
    source.resume((("z", 3, None),), ended)
    assert [frame[0] for frame in source] == ["z"]


def test_a_slow_read_during_a_break_is_sent_after_the_reconnect_not_lost(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stream breaks while the sender is still reading the next file (a slow disk); the break is
    reported within a second, before that read ends. The frame it reads is sent on the next stream, in
    its place, and the folder is not read from two threads at once."""
    drive = _drive_of(tmp_path, [_kitti_points(kitti_bins)[::4]] * 6)
    reading, restarted = threading.Event(), threading.Event()
    load = replay.load_sweep

    def slow_load(sweep_file, **kwargs):
        if sweep_file.frame_id == "000003":
            reading.set()
            assert restarted.wait(WAIT_S)  # the read spans the break and its report
        return load(sweep_file, **kwargs)

    lates: list[object] = []
    resume = replay._Resumable.resume

    def watched(self, unsent, late):
        lates.append(late)
        return resume(self, unsent, late)

    monkeypatch.setattr(replay, "load_sweep", slow_load)
    monkeypatch.setattr(replay._Resumable, "resume", watched)
    out = tmp_path / "slow.jsonl"

    def reading_000003_after_three_answers() -> None:
        assert reading.wait(WAIT_S)
        wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) == 3, "frames 0-2 answered")

    result = _replay_across_a_restart(
        ready_engine(detector, stream_policy="queue"),
        ready_engine(detector, stream_policy="queue"),
        drive,
        out,
        then=reading_000003_after_three_answers,
        after_stop=lambda: (wait_until(lambda: lates, "the break's report"), restarted.set()),
    )
    assert "error" not in result, result
    lines = read_lines(out)
    assert [(line["seq"], line["frame_id"], line["status"]) for line in lines] == [
        (i, f"{i:06d}", "OK") for i in range(6)
    ]
    assert result["summary"].reconnects == 1
    assert len(lates) == 1 and lates[0] is not None, "the break did not come while 000003 was read"


def test_a_folder_of_bins_with_a_ring_column_replays_with_fields(
    server, kitti_bins: list[Path], tmp_path: Path, capsys
) -> None:
    """N×5 .bin files (with ring) were skipped as unreadable, their hint naming a flag replay lacked."""
    points = _kitti_points(kitti_bins)[::8]
    points = points[: len(points) - (len(points) % 4 == 0)]  # no whole 16-byte rows in 5-column files
    folder = tmp_path / "five"
    folder.mkdir()
    ring = np.zeros((len(points), 1), np.float32)
    for i in range(2):
        np.concatenate([points, ring], axis=1).astype("<f4").tofile(folder / f"{i:06d}.bin")
    out = tmp_path / "five.jsonl"
    argv = [str(folder), "--server", target(server), "--out", str(out), "--rate", "0", "--quiet"]
    assert cli_replay.main([*argv, "--fields", "x,y,z,intensity,ring"]) == 0, capsys.readouterr().err
    assert [line["status"] for line in read_lines(out)] == ["OK", "OK"]
    assert cli_replay.main(argv) == 1  # every file skipped (no frame answered OK): the hint names the flag
    assert "lasernet's --fields" in capsys.readouterr().err


def test_a_pcd_of_only_missing_returns_is_answered_with_no_detections(server, tmp_path: Path) -> None:
    """A blocked sensor's frame (every return NaN): `lasernet detect` answers it with no detections, the
    replay sent it empty and the server refused it, "DetectRequest.points is empty"."""
    folder = tmp_path / "blocked"
    folder.mkdir()
    head = "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
    (folder / "000000.pcd").write_text(
        head + "WIDTH 50\nHEIGHT 1\nPOINTS 50\nDATA ascii\n" + "nan nan nan 0\n" * 50
    )
    out = tmp_path / "blocked.jsonl"
    argv = [str(folder), "--server", target(server), "--out", str(out), "--rate", "0", "--quiet"]
    assert cli_replay.main(argv) == 0
    (line,) = read_lines(out)
    assert line["status"] == "OK" and line["detections"] == [], line


def test_a_stopped_replay_answers_and_writes_every_frame_it_sent(server, drive: Path, tmp_path: Path) -> None:
    """What the first Ctrl-C or SIGTERM does (the CLI sets ``stop``): nothing more is sent, the frames in
    flight are answered and written, and the summary agrees with the file."""
    out = tmp_path / "stopped.jsonl"
    stop = threading.Event()
    config = replay.ReplayConfig(
        directory=drive, target=target(server), out=out, rate_hz=None, loop=True, quiet=True
    )
    stopper = threading.Thread(
        target=lambda: (
            wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) >= 4, "answers"),
            stop.set(),
        )
    )
    stopper.start()
    summary = replay.run_replay(config, stop=stop)
    stopper.join(WAIT_S)
    lines = read_lines(out)
    assert summary.interrupted and summary.lost == 0 and summary.reconnects == 0
    assert len(lines) == summary.sent == summary.answered >= 4
    assert [line["seq"] for line in lines] == list(range(len(lines)))
    assert {line["status"] for line in lines} == {"OK"}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_the_first_ctrl_c_or_sigterm_stops_the_command_with_a_line_for_every_frame_sent(
    server, drive: Path, tmp_path: Path, signum: int
) -> None:
    out = tmp_path / "signalled.jsonl"
    command = [sys.executable, "-m", "service.cli", "replay", str(drive), "--server", target(server),
               "--rate", "20", "--loop", "--out", str(out), "--quiet"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) >= 3, "the first answers")
        process.send_signal(signum)
        stdout, stderr = process.communicate(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 128 + signum, stderr
    assert "stopping after the frames in flight" in stderr and "Traceback" not in stderr
    lines = read_lines(out)
    numbers = summary_numbers(stdout)
    assert "interrupted" in stdout and f"wrote {len(lines)} line(s)" in stdout
    assert numbers["sent"] == numbers["answered"] == numbers["ok"] == len(lines) and numbers["lost"] == 0
    assert [line["seq"] for line in lines] == list(range(len(lines)))


def test_ctrl_c_while_connecting_stops_at_once_not_after_the_connect_timeout(
    drive: Path, tmp_path: Path
) -> None:
    (tmp_path / "never.jsonl").write_text('{"frame_id": "an earlier run"}\n')
    with unused_port() as port:
        command = [sys.executable, "-m", "service.cli", "replay", str(drive), "--server", f"127.0.0.1:{port}",
                   "--connect-timeout", "60", "--out", str(tmp_path / "never.jsonl"), "--quiet"]  # fmt: skip
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(1.5)  # started, and waiting for a server that is not there
            start = time.monotonic()
            process.send_signal(signal.SIGINT)
            stdout, stderr = process.communicate(timeout=WAIT_S)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    assert process.returncode == 130, stderr
    assert time.monotonic() - start < 5.0 and "Traceback" not in stderr
    assert "interrupted" in stdout and summary_numbers(stdout)["sent"] == 0
    assert "wrote 0 line(s)" in stdout and (tmp_path / "never.jsonl").read_text() == ""  # as it says


def test_a_stop_while_reconnecting_ends_the_replay_with_its_summary(
    detector: Detector, drive: Path, tmp_path: Path
) -> None:
    """Ctrl-C or SIGTERM during the back-off after a break: the summary, marked interrupted, with every
    line written (it was an AttributeError on the None the reconnect returns, and no summary)."""
    out = tmp_path / "stopped.jsonl"
    server = create_grpc_server(ready_engine(detector), address="127.0.0.1:0")
    server.start()
    stop = threading.Event()
    config = replay.ReplayConfig(
        directory=drive, target=f"127.0.0.1:{server.port}", out=out, rate_hz=20, loop=True, quiet=True
    )
    found: list[object] = []
    thread = threading.Thread(
        target=lambda: found.append(replay.run_replay(config, stderr=io.StringIO(), stop=stop))
    )
    thread.start()
    try:
        wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) >= 2, "the first answers")
        server.stop(0).wait(WAIT_S)  # gone: the replay backs off and reconnects
        time.sleep(1.0)
        stop.set()
        thread.join(WAIT_S)
        assert not thread.is_alive(), "the replay did not stop"
    finally:
        server.stop(0)
        stop.set()
        thread.join(WAIT_S)
    (summary,) = found
    assert summary.interrupted and summary.sent == len(read_lines(out)) > 0  # type: ignore[attr-defined]


def _drain_leaving_the_queue_undetected(server, engine: GatedEngine, first=lambda: None) -> None:
    """Stop ``server`` as a drain does once ``engine`` holds a stream's frame in its detection and two more
    wait in the stream's queue: the held one ends within the grace, the queued ones (which may start in
    the grace's first half only, 0.5 s) are refused undetected. ``first`` runs just before the stop."""
    engine.wait_entered()
    waiting = lambda: engine.metrics.registry.get_sample_value("lasernet_stream_waiting_frames") or 0  # noqa: E731
    wait_until(lambda: waiting() >= 2, "frames to wait in the stream's queue")
    first()
    stopping = server.stop(1.0)
    time.sleep(0.7)
    engine.gate.set()
    stopping.wait(WAIT_S)


def _replay_stopped_as_its_server_drains(
    engine: GatedEngine, directory: Path, out: Path
) -> replay.ReplaySummary:
    """A looping replay of ``directory`` into ``out``, stopped together with its server's drain (as
    :func:`_drain_leaving_the_queue_undetected` leaves it); its summary."""
    config = replay.ReplayConfig(
        directory=directory, target="127.0.0.1:1", out=out, rate_hz=None, loop=True, max_frames=40, quiet=True
    )
    stop = threading.Event()
    done: dict = {}
    with serving(engine) as server:
        config = replace(config, target=target(server))
        thread = threading.Thread(
            target=lambda: done.setdefault("summary", replay.run_replay(config, stop=stop)), daemon=True
        )
        thread.start()
        _drain_leaving_the_queue_undetected(server, engine, first=stop.set)
        thread.join(WAIT_S)
        assert not thread.is_alive()
    return done["summary"]


def test_a_replay_stopped_as_its_server_drains_writes_the_frames_the_drain_left_undetected(
    detector: Detector, drive: Path, tmp_path: Path
) -> None:
    """Logger and server stopped together (``docker compose down``): the server's drain answers the frame
    it detects and refuses the queued ones undetected, to be sent again; the replay, stopping, sends
    nothing again, and those sent frames had no line and were counted nowhere. Now each is LOST, said
    so, and the summary counts every line."""
    engine = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=4)
    out = tmp_path / "drained.jsonl"
    summary = _replay_stopped_as_its_server_drains(engine, drive, out)
    lines = read_lines(out)
    statuses = [line["status"] for line in lines]
    assert statuses[0] == "OK" and "LOST" in statuses
    assert all("refused it undetected" in line["message"] for line in lines if line["status"] == "LOST")
    assert summary.sent == len(lines) and summary.lost == statuses.count("LOST")
    assert sorted(line["seq"] for line in lines) == list(range(len(lines)))


def test_frames_this_client_refused_among_those_a_drain_left_undetected_get_their_lines(
    detector: Detector, kitti_bins: list[Path], tmp_path: Path
) -> None:
    """Sweeps over the server's message limit (refused here, not sent) between frames the drain refused
    undetected went back with them to be answered in their turn; a replay that stopped there wrote no
    line for them, counted nowhere (seqs missing from the output)."""
    folder = tmp_path / "mixed"
    folder.mkdir()
    small = np.fromfile(kitti_bins[0], "<f4").reshape(-1, 4)[:3000]
    for i in range(6):
        small.tofile(folder / f"{2 * i:06d}.bin")
        shutil.copy(kitti_bins[0], folder / f"{2 * i + 1:06d}.bin")  # 1.9 MB: over the 1 MiB limit
    engine = ready_engine(
        detector, GatedEngine, stream_policy="queue", stream_queue_size=4, grpc_max_message_bytes=1 << 20
    )
    out = tmp_path / "mixed.jsonl"
    summary = _replay_stopped_as_its_server_drains(engine, folder, out)
    lines = read_lines(out)
    assert [line["seq"] for line in lines] == list(range(len(lines)))  # each once, in order
    statuses = [line["status"] for line in lines]
    assert "LOST" in statuses and summary.lost == statuses.count("LOST")
    assert summary.lines == len(lines) and summary.not_sent == statuses.count("INVALID_ARGUMENT")
    for line in lines:
        big = int(line["frame_id"]) % 2 == 1
        assert (line["status"] == "INVALID_ARGUMENT" and "not sent" in line["message"]) == big, line


def _stop_the_servers_of_one_port(stop: threading.Event, gated: GatedEngine, first, second) -> None:
    """Stop a replay and the two servers one port had in turn (the second may not have started), the gated
    engine's detections let go so that no thread stays blocked."""
    stop.set()
    gated.gate.set()
    first.stop(0)
    if second is not None:
        second.stop(0).wait(WAIT_S)


def test_a_replay_stopped_on_the_stream_after_a_drain_writes_the_frames_the_drain_left_undetected(
    detector: Detector, drive: Path, tmp_path: Path
) -> None:
    """The drain's refused frames are sent again first on the next stream; a stop that comes as that
    stream opens sends none of them, and they had no line (the stop at the break itself wrote them)."""
    held = ready_engine(detector, GatedEngine, stream_policy="queue", stream_queue_size=4)
    first = create_grpc_server(held, address="127.0.0.1:0")
    first.start()
    port = first.port
    out = tmp_path / "after-drain.jsonl"
    config = replay.ReplayConfig(
        directory=drive, target=f"127.0.0.1:{port}", out=out, rate_hz=None, loop=True, max_frames=40,
        progress_every_s=0.1,
    )  # fmt: skip
    stop = threading.Event()

    class StopOnReconnect(io.StringIO):  # Ctrl-C as the replay says it is back
        def write(self, text: str) -> int:
            if "reconnected to" in text:
                stop.set()
            return super().write(text)

    done: dict = {}
    err = StopOnReconnect()
    thread = threading.Thread(
        target=lambda: done.setdefault("summary", replay.run_replay(config, stderr=err, stop=stop)),
        daemon=True,
    )
    second = None
    thread.start()
    try:
        _drain_leaving_the_queue_undetected(first, held)
        second = create_grpc_server(ready_engine(detector, GatedEngine), address=f"127.0.0.1:{port}")
        second.start()  # its detections wait at a gate never opened: nothing resent is answered
        thread.join(WAIT_S * 2)
        assert not thread.is_alive(), err.getvalue()
    finally:
        _stop_the_servers_of_one_port(stop, held, first, second)
    summary = done["summary"]
    lines = read_lines(out)
    assert summary.sent == len(lines) and sorted(line["seq"] for line in lines) == list(range(len(lines)))
    assert any("refused it undetected" in line["message"] for line in lines if line["status"] == "LOST")


def test_a_server_that_stops_answering_is_said_on_the_progress_line(
    detector: Detector, drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stuck server keeps its connection (its keepalive answers), so the stream waits for it: the
    progress line said nothing for as long, now it says how long no answer came and that it waits."""
    monkeypatch.setattr(replay, "STALL_S", 0.5)
    engine = ready_engine(detector, GatedEngine)
    with serving(engine) as stuck:
        config = replay.ReplayConfig(
            directory=drive, target=target(stuck), out=tmp_path / "stuck.jsonl", max_frames=2,
            progress_every_s=0.1,
        )  # fmt: skip
        err = io.StringIO()
        done: dict = {}
        thread = threading.Thread(
            target=lambda: done.setdefault("summary", replay.run_replay(config, stderr=err)), daemon=True
        )
        thread.start()
        engine.wait_entered()  # the first frame is held by the server
        wait_until(lambda: "no answer for" in err.getvalue(), "the progress line to say the server is silent")
        engine.gate.set()
        thread.join(WAIT_S)
    line = next(line for line in err.getvalue().splitlines() if "no answer for" in line)
    assert "the oldest '000000'" in line and "slow or stuck" in line
    assert done["summary"].answered == 2


def test_a_server_stuck_after_a_reconnect_is_said_on_the_progress_line(
    detector: Detector, drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stall line was held back until the outage's first answer: a server that took the new stream
    and answered nothing left the replay silent (17 s and counting) after "reconnected"."""
    monkeypatch.setattr(replay, "STALL_S", 0.5)
    first = create_grpc_server(ready_engine(detector, stream_policy="queue"), address="127.0.0.1:0")
    first.start()
    port = first.port
    stuck_engine = ready_engine(detector, GatedEngine, stream_policy="queue")
    stuck = None
    err = io.StringIO()
    out = tmp_path / "stuck-after.jsonl"
    config = replay.ReplayConfig(
        directory=drive, target=f"127.0.0.1:{port}", out=out, rate_hz=20, loop=True, max_frames=200,
        progress_every_s=0.1,
    )  # fmt: skip
    stop = threading.Event()
    thread = threading.Thread(target=lambda: replay.run_replay(config, stderr=err, stop=stop), daemon=True)
    thread.start()
    try:
        wait_until(lambda: out.is_file() and len(out.read_text().splitlines()) >= 2, "the first answers")
        first.stop(0).wait(WAIT_S)
        stuck = create_grpc_server(stuck_engine, address=f"127.0.0.1:{port}")
        stuck.start()
        wait_until(lambda: "reconnected to" in err.getvalue(), "the reconnect")
        after = lambda: err.getvalue().split("reconnected to", 1)[1]  # noqa: E731
        wait_until(lambda: "no answer for" in after(), "the progress line to say the new server is silent")
    finally:
        _stop_the_servers_of_one_port(stop, stuck_engine, first, stuck)
        thread.join(WAIT_S)
    assert "slow or stuck" in after()


def test_frames_waiting_for_their_send_time_are_not_a_silent_server(
    server, drive: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At a rate slower than the stall time the sender holds each frame for most of a period before it
    sends it: answered at once, it is no "no answer for" (at 0.2 Hz the line came every frame)."""
    monkeypatch.setattr(replay, "STALL_S", 0.3)
    config = replay.ReplayConfig(
        directory=drive, target=target(server), out=tmp_path / "slow.jsonl", max_frames=3, rate_hz=1.0,
        progress_every_s=0.1,
    )  # fmt: skip
    err = io.StringIO()
    summary = replay.run_replay(config, stderr=err)
    assert summary.answered == 3
    assert "no answer for" not in err.getvalue(), err.getvalue()


def test_the_reconnect_after_a_refusal_waits_at_least_the_servers_pushback(server, tmp_path: Path) -> None:
    """A draining or busy server asks a retry to wait (grpc-retry-pushback-ms): the replay's first
    reconnect waits that long, where its back-off alone would have come back at once."""
    from service.client import StreamBrokenError

    config = replay.ReplayConfig(
        directory=tmp_path, target=target(server), out=tmp_path / "o.jsonl",
        backoff=replay.Backoff(initial_s=0.001, max_s=0.001),
    )  # fmt: skip
    broken = StreamBrokenError(
        grpc.StatusCode.UNAVAILABLE, "draining", config.target, answered=0, unanswered=(), unsent=(),
        retry_after_s=0.6,
    )  # fmt: skip
    waits = {}
    for pushback in (None, 0.6):
        start = time.monotonic()
        client = replay._reconnect(
            config, replay._Outage(broken, start), random.Random(0), replay.ReplaySummary(target="t"),
            threading.Event(), pushback_s=pushback,
        )  # fmt: skip
        waits[pushback] = time.monotonic() - start
        client.close()
    assert waits[0.6] >= 0.6 > waits[None]


def test_a_stream_refused_at_once_backs_off_and_gives_up_within_the_reconnect_timeout(
    detector: Detector, drive: Path, tmp_path: Path
) -> None:
    """Every Detector call of the server taken (RESOURCE_EXHAUSTED as each stream opens): the outage runs
    from the first refusal, so the back-off grows and --reconnect-timeout ends it, where a clock restarted
    at each refusal reconnected five times a second forever."""
    from service.protos import detector_pb2 as pb
    from service.protos import detector_pb2_grpc as pb_grpc
    from tests.service.grpc_helpers import Feeder, sweep_bytes

    engine = ready_engine(detector, grpc_max_concurrent_rpcs=1)
    with serving(engine) as busy, grpc.insecure_channel(target(busy)) as channel:
        feeder = Feeder()  # holds the server's one Detector call
        held = pb_grpc.DetectorStub(channel).StreamDetect(iter(feeder), timeout=WAIT_S)
        feeder.send(pb.DetectRequest(frame_id="held", points=sweep_bytes(np.random.default_rng(0), 100)))
        assert next(held).status == pb.FRAME_STATUS_OK
        config = replay.ReplayConfig(
            directory=drive, target=target(busy), out=tmp_path / "busy.jsonl", rate_hz=None, loop=True,
            quiet=True, reconnect_timeout_s=2.0,
        )  # fmt: skip
        start = time.monotonic()
        err = io.StringIO()
        with pytest.raises(replay.ReplayError, match="kept refusing the stream for 2 s") as info:
            replay.run_replay(config, stderr=err)
        elapsed = time.monotonic() - start
        feeder.close()
        refusals = engine.metrics.requests.labels("grpc", "StreamDetect", "overloaded")._value.get()
    assert 2.0 <= elapsed < 2.0 + config.connect_timeout_s + 2.0
    summary = info.value.summary
    # back-off from 0.2 s, doubling: at most 4 waits fit in 2 s (0.1 + 0.2 + 0.4 + 0.8 at the least), so at
    # most 5 streams were refused
    assert summary is not None and summary.answered == 0 and 1 <= refusals <= 5
    # Said once as what it is, a busy server: not a lost server "reconnected" after every refusal.
    assert summary.reconnects == 0 and "reconnected" not in err.getvalue()
    assert err.getvalue().count("refused the stream") == 1 and "LASERNET_GRPC_MAX_CONCURRENT_RPCS" in str(
        info.value
    )
    # the server refused every stream as it opened and detected nothing: the frames the replay had sent
    # it before the refusal came (in some runs none) are written once each, LOST as refused undetected
    # (they had no line), nothing as answered
    lines = read_lines(config.out)
    assert summary.lost == len(lines) == summary.sent
    assert all(line["status"] == "LOST" and "refused it undetected" in line["message"] for line in lines)


def test_an_out_that_is_one_of_the_sweeps_is_refused_before_anything_is_sent(
    drive: Path, tmp_path: Path, capsys
) -> None:
    """Opened for writing, it was emptied before it was read (and the replay went on, status 0); a folder
    as --out is refused at once too, not after the connection. No server is needed for either."""
    sweep = sorted((drive / "training" / "velodyne").glob("*.bin"))[0]
    before = sweep.read_bytes()
    with unused_port() as port:
        for out, message in ((sweep, "is one of this command's inputs"), (tmp_path, "is a directory")):
            code = cli_replay.main(
                [str(drive), "--server", f"127.0.0.1:{port}", "--out", str(out), "--quiet"]
            )
            assert code == 2
            err = capsys.readouterr().err
            assert message in err and "cannot reach" not in err
    assert sweep.read_bytes() == before


def test_no_server_fails_fast_with_one_clear_line(drive: Path, tmp_path: Path, capsys) -> None:
    with unused_port() as port:
        where = f"127.0.0.1:{port}"
        start = time.monotonic()
        code = cli_replay.main(
            [str(drive), "--server", where, "--connect-timeout", "1", "--out", str(tmp_path / "x.jsonl")]
        )
        elapsed = time.monotonic() - start
    captured = capsys.readouterr()
    assert code == 2
    assert elapsed < 4.0
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lasernet replay: error: cannot reach")
    assert where in lines[0] and "add --tls" in lines[0]  # a plaintext replay to a TLS server looks the same


def test_a_server_whose_model_is_not_ready_is_said_to_answer_not_to_be_unreachable(
    detector: Detector, drive: Path, tmp_path: Path, capsys
) -> None:
    """Its health says NOT_SERVING (the model loading, or failed, or the server draining): "cannot reach …
    is lasernet serve running there … add --tls" sent the user the wrong way, and "still loading" the user
    of a draining one."""
    loading = DetectionEngine(ready_engine(detector).settings, detector=detector)  # never loaded
    with serving(loading) as server:
        argv = [str(drive), "--server", target(server), "--connect-timeout", "1"]
        code = cli_replay.main([*argv, "--out", str(tmp_path / "x.jsonl")])
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "answers but was not ready within 1 s" in line and "NOT_SERVING" in line
    assert "cannot reach" not in line and "--tls" not in line
    assert "the model is still loading; retry shortly (a longer --connect-timeout waits for it)" in line
    # a draining server's health says NOT_SERVING too: it is said to be shutting down, not loading
    draining = ready_engine(detector)
    with serving(draining) as server:
        draining.begin_drain()
        argv = [str(drive), "--server", target(server), "--connect-timeout", "1"]
        code = cli_replay.main([*argv, "--out", str(tmp_path / "y.jsonl")])
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "NOT_SERVING" in line and "the server is shutting down" in line
    assert "loading" not in line


def test_a_tls_server_it_cannot_trust_or_that_wants_a_client_certificate_is_said_so(
    detector: Detector, drive: Path, tmp_path: Path, capsys
) -> None:
    """--tls against a server whose certificate the system roots do not hold said "cannot reach … is
    lasernet serve running there?", the port and the server being right; a mutual-TLS server refusing
    a replay without --cert likewise, without a word about the certificate."""
    certs = make_certificates(tmp_path)
    engine = ready_engine(
        detector, tls_cert_file=certs.server_cert, tls_key_file=certs.server_key, grpc_client_ca_file=certs.ca
    )
    with serving(engine) as server:
        argv = [
            str(drive),
            "--server",
            target(server),
            "--connect-timeout",
            "1",
            "--out",
            str(tmp_path / "x"),
        ]
        assert cli_replay.main([*argv, "--tls"]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert "presents a certificate this client does not trust" in line and "--ca FILE" in line, line
        assert cli_replay.main([*argv, "--ca", str(certs.ca)]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert "cannot reach" in line and "add --cert FILE --key FILE" in line, line


def test_a_refused_api_key_ends_the_replay_instead_of_reconnecting(
    detector: Detector, drive: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "keys.jsonl"
    with serving(ready_engine(detector, api_keys="right-key")) as locked:
        argv = [str(drive), "--server", target(locked), "--rate", "0", "--out", str(out), "--quiet",
                "--api-key-env", "REPLAY_TEST_KEY"]  # fmt: skip
        monkeypatch.setenv("REPLAY_TEST_KEY", "right-key")
        assert cli_replay.main(argv) == 0
        assert {line["status"] for line in read_lines(out)} == {"OK"}
        monkeypatch.setenv("REPLAY_TEST_KEY", "wrong-key")
        start = time.monotonic()
        assert cli_replay.main(argv) == 2
        assert time.monotonic() - start < 5.0
        err = capsys.readouterr().err
        assert "UNAUTHENTICATED" in err and "wrong-key" not in err
        monkeypatch.delenv("REPLAY_TEST_KEY")
        assert cli_replay.main(argv) == 2
        assert "REPLAY_TEST_KEY" in capsys.readouterr().err


def test_replays_a_simulated_drive_with_its_ring_ids(server, tmp_path: Path, capsys) -> None:
    from model_export.data.simulator import write_frames

    drive = write_frames(tmp_path / "sim", 2, seed=3, builtin_statistics=True, progress=False)
    out = tmp_path / "sim.jsonl"
    assert (
        cli_replay.main([str(drive), "--server", target(server), "--rate", "0", "--out", str(out), "--quiet"])
        == 0
    )
    lines = read_lines(out)
    assert [line["frame_id"] for line in lines] == ["000000", "000001"]
    assert all(line["status"] == "OK" for line in lines)
    # The simulator's exact laser ids went along as the ring field.
    assert {line["ring_method"] for line in lines} == {"field"}
    assert lines[0]["num_points"] == read_sweep(drive / "velodyne" / "000000.bin").num_points


def test_score_floors_go_with_every_frame(server, tmp_path: Path, capsys) -> None:
    """--min-scores: every frame asks for the floors; each line has the unfloored detections at or above them
    and says which floors the server applied; a class the model lacks is each frame's INVALID_ARGUMENT."""
    from model_export.data.simulator import write_frames

    drive = write_frames(tmp_path / "sim", 3, seed=3, builtin_statistics=True, progress=False)
    base = [str(drive), "--server", target(server), "--rate", "0", "--quiet"]
    assert cli_replay.main([*base, "--out", str(tmp_path / "all.jsonl")]) == 0
    plain = read_lines(tmp_path / "all.jsonl")
    assert all(line["model"]["min_scores"] == {} for line in plain)
    scores = sorted(d["score"] for line in plain for d in line["detections"] if d["label"] == "pedestrian")
    assert len(scores) >= 2, "the tiny model must find pedestrians in these frames, or this test is void"
    # between two scores: the lines carry them rounded to float32, the server compares the exact ones
    k = next(k for k in range(len(scores) // 2, len(scores)) if scores[k] > scores[k - 1])
    floor = (scores[k - 1] + scores[k]) / 2
    assert (
        cli_replay.main(
            [*base, "--out", str(tmp_path / "floored.jsonl"), "--min-scores", f"pedestrian:{floor!r}"]
        )
        == 0
    )
    floored = read_lines(tmp_path / "floored.jsonl")
    for mine, theirs in zip(floored, plain, strict=True):
        assert mine["status"] == "OK" and mine["model"]["min_scores"] == {"pedestrian": floor}
        kept = [d for d in theirs["detections"] if d["label"] != "pedestrian" or d["score"] >= floor]
        assert [(d["label"], d["score"]) for d in mine["detections"]] == [
            (d["label"], d["score"]) for d in kept
        ]
    assert sum(len(line["detections"]) for line in floored) < sum(len(line["detections"]) for line in plain)
    capsys.readouterr()
    # every frame refused: the lines say why, and the status is 1 (a script must not read it as done)
    assert cli_replay.main([*base, "--out", str(tmp_path / "car.jsonl"), "--min-scores", "car:1"]) == 1
    refused = read_lines(tmp_path / "car.jsonl")
    assert {line["status"] for line in refused} == {"INVALID_ARGUMENT"}
    assert all("min_scores: no class 'car'" in line["message"] for line in refused)
    assert "no frame was answered OK (3 sent" in capsys.readouterr().err


def test_intensity_scale_replays_a_0_255_sensors_files_as_the_same_sweeps(server, tmp_path, capsys) -> None:
    """--intensity-scale 255: a drive whose files hold 0-255 intensities is answered as the same drive in
    [0, 1]; without it every file is unreadable, and the summary says so."""
    from model_export.data.simulator import write_frames

    drive = write_frames(tmp_path / "sim", 2, seed=3, builtin_statistics=True, progress=False)
    scaled = tmp_path / "sim-0-255"
    shutil.copytree(drive, scaled)
    for path in sorted((scaled / "velodyne").glob("*.bin")):
        points = np.fromfile(path, dtype="<f4").reshape(-1, 4).copy()
        points[:, 3] *= 255.0
        points.tofile(path)
    base = ["--server", target(server), "--rate", "0", "--quiet"]
    assert cli_replay.main([str(drive), *base, "--out", str(tmp_path / "plain.jsonl")]) == 0
    plain = read_lines(tmp_path / "plain.jsonl")
    out = tmp_path / "scaled.jsonl"
    assert cli_replay.main([str(scaled), *base, "--out", str(out), "--intensity-scale", "255"]) == 0
    read = read_lines(out)
    assert [line["status"] for line in read] == ["OK", "OK"]
    for mine, theirs in zip(read, plain, strict=True):
        assert [d["label"] for d in mine["detections"]] == [d["label"] for d in theirs["detections"]]
        assert [d["score"] for d in mine["detections"]] == pytest.approx(
            [d["score"] for d in theirs["detections"]], rel=1e-5
        )
    capsys.readouterr()
    assert cli_replay.main([str(scaled), *base, "--out", str(out)]) == 1  # no file readable
    captured = capsys.readouterr()
    assert summary_numbers(captured.out)["unreadable"] == 2 and "--intensity-scale" in captured.err


def test_skips_unreadable_files_and_reports_them(
    server, kitti_bins: list[Path], tmp_path: Path, capsys
) -> None:
    folder = tmp_path / "flat"
    folder.mkdir()
    shutil.copy(kitti_bins[0], folder / "a.bin")
    (folder / "b.bin").write_bytes(b"\x00" * 7)  # not whole float32 rows
    np.save(folder / "c.npy", read_sweep(kitti_bins[1]).points)
    (folder / "notes.txt").write_text("not a sweep")
    (folder / "d.bin").write_bytes(b"")  # a logger's cut-off write: skipped as detect refuses it
    out = tmp_path / "flat.jsonl"
    assert cli_replay.main([str(folder), "--server", target(server), "--rate", "0", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert [line["frame_id"] for line in read_lines(out)] == ["a", "c"]
    assert summary_numbers(captured.out)["unreadable"] == 2
    assert "b.bin" in captured.err and "d.bin: the sweep has no points" in captured.err


def test_a_looping_replay_warns_of_an_unreadable_file_once_and_skips_it_after(
    server, kitti_bins: list[Path], tmp_path: Path, capsys
) -> None:
    """Each pass of --loop warned again and counted the file again ("unreadable files 3" for one file)."""
    folder = tmp_path / "flat"
    folder.mkdir()
    shutil.copy(kitti_bins[0], folder / "a.bin")
    (folder / "b.bin").write_bytes(b"\x00" * 7)
    out = tmp_path / "loop.jsonl"
    argv = [
        str(folder),
        "--server",
        target(server),
        "--rate",
        "0",
        "--loop",
        "--frames",
        "3",
        "--out",
        str(out),
    ]
    assert cli_replay.main([*argv, "--quiet"]) == 0
    captured = capsys.readouterr()
    assert [line["frame_id"] for line in read_lines(out)] == ["a", "a", "a"]
    assert summary_numbers(captured.out)["unreadable"] == 1
    assert captured.err.count("b.bin") == 1 and "every later pass" in captured.err


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "not an .npy array of laser ids"),  # a logger killed mid-write
        (b"\x93NUMPY garbage", "not an .npy array of laser ids"),
        ("strings", "laser ids must be integers, got <U1"),
        ("short", r"\(3,\) laser ids for a sweep of 4 points"),
        ("huge", r"\(1000000000000,\) laser ids for a sweep of 4 points|not an \.npy array"),  # 1.8 TiB
        ("out of range", r"laser ids must lie in \[0, 255\], got 0\.\.300"),
    ],
)
def test_a_bad_rings_file_is_an_invalid_sweep_naming_the_file(tmp_path: Path, content, problem) -> None:
    sweep = tmp_path / "000000.bin"
    np.column_stack([np.arange(12, dtype=np.float32).reshape(4, 3) + 5, np.full(4, 0.5, np.float32)]).tofile(
        sweep
    )
    rings = tmp_path / "000000.npy"
    if content == "strings":
        np.save(rings, np.array(list("abcd")))
    elif content == "short":
        np.save(rings, np.arange(3, dtype=np.int16))
    elif content == "huge":  # a header claiming 10^12 ids: allocated whole, a MemoryError and a traceback
        with rings.open("wb") as f:
            np.lib.format.write_array_header_1_0(
                f, {"descr": "<i2", "fortran_order": False, "shape": (10**12,)}
            )
            f.write(np.arange(4, dtype=np.int16).tobytes())
    elif content == "out of range":
        np.save(rings, np.array([0, 1, 2, 300], dtype=np.int16))
    else:
        rings.write_bytes(content)
    with pytest.raises(InvalidSweepError, match=problem) as info:
        replay.load_sweep(replay.SweepFile(sweep, "000000", rings))
    assert str(rings) in str(info.value)
    np.save(rings, np.arange(4, dtype=np.int16))
    assert replay.load_sweep(replay.SweepFile(sweep, "000000", rings)).ring.tolist() == [0, 1, 2, 3]


def test_a_sweep_with_a_rings_file_is_read_up_to_its_max_points(tmp_path: Path) -> None:
    """--max-points raised the limit for the sweep, then adding its ring column checked the points again
    against the default 300 000: a 350 000-point simulated sweep was skipped with --max-points 400000."""
    n = DEFAULT_MAX_POINTS + 10
    sweep = tmp_path / "000000.bin"
    points = np.zeros((n, 4), np.float32)
    points[:, 0] = np.linspace(1, 50, n)
    points.tofile(sweep)
    rings = tmp_path / "000000.npy"
    np.save(rings, (np.arange(n) % 64).astype(np.int16))
    loaded = replay.load_sweep(replay.SweepFile(sweep, "000000", rings), max_points=n)
    assert loaded.num_points == n and loaded.ring.tolist()[:3] == [0, 1, 2]
    with pytest.raises(InvalidSweepError, match="more than the limit"):
        replay.load_sweep(replay.SweepFile(sweep, "000000", rings))


def test_find_sweeps_layouts(tmp_path: Path) -> None:
    kitti = tmp_path / "kitti" / "training" / "velodyne"
    kitti.mkdir(parents=True)
    for name in ("000001.bin", "000000.bin"):
        (kitti / name).write_bytes(b"")
    layout, files = replay.find_sweeps(tmp_path / "kitti")
    assert "KITTI" in layout and [f.frame_id for f in files] == ["000000", "000001"]

    sim = tmp_path / "sim"
    (sim / "velodyne").mkdir(parents=True)
    (sim / "rings").mkdir()
    (sim / "velodyne" / "000000.bin").write_bytes(b"")
    (sim / "rings" / "000000.npy").write_bytes(b"")
    (sim / "meta.json").write_text('{"format": "lasernet-sim"}')
    layout, files = replay.find_sweeps(sim)
    assert "simulated" in layout and files[0].ring_path == sim / "rings" / "000000.npy"
    (sim / "meta.json").write_text('{"notes": "a real KITTI copy"}')  # not the simulator's: KITTI
    assert replay.find_sweeps(sim)[0].startswith("KITTI velodyne/")

    empty = tmp_path / "empty"
    (empty / "velodyne").mkdir(parents=True)
    (empty / "notes.txt").write_text("not a sweep")
    with pytest.raises(replay.ReplayError, match="no sweeps found"):
        replay.find_sweeps(empty)
    with pytest.raises(replay.ReplayError, match="no such folder"):
        replay.find_sweeps(tmp_path / "missing")


def test_bad_flags_are_one_line_errors(drive: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    base = [str(drive), "--server", "127.0.0.1:1", "--out", str(tmp_path / "x.jsonl")]
    not_pem = tmp_path / "ca.der"
    not_pem.write_bytes(b"\x30\x82\x01\x0a binary, not PEM")
    for extra, words in ((["--rate", "-1"], "--rate"), (["--frames", "0"], "--frames"),
                         (["--cert", str(drive)], "--cert and --key"),
                         (["--progress-every", "0"], "--progress-every"),
                         (["--connect-timeout", "2e9"], "--connect-timeout must be a number of seconds in"),
                         (["--ca", str(not_pem)], f"--ca {not_pem} is not a PEM file"),
                         (["--ca", str(tmp_path / "missing.pem")], "missing.pem does not exist"),
                         (["--ca", str(tmp_path)], "is a directory, not a file"),
                         (["--min-scores", "vehicle=1"], "--min-scores: 'vehicle=1' is not CLASS:SCORE"),
                         (["--min-scores", "bike:-1"], "the floor of 'bike' must be"),
                         (["--server", "http://127.0.0.1:8000"], "takes the gRPC address"),
                         # `--server "$VAR"` unset, and a key with a byte-order mark: ValueError
                         # tracebacks from the client once connecting
                         (["--server", ""], "--server is empty"),
                         (["--api-key-env", "BOM_KEY"], "characters gRPC metadata cannot carry"),
                         ):  # fmt: skip
        monkeypatch.setenv("BOM_KEY", "\ufeffkey-1")
        assert cli_replay.main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    # TLS material that does not hold what its flag says, named by the flag (gRPC reported the server
    # unreachable: "is lasernet serve running there?")
    certs = make_certificates(tmp_path)
    for extra, words in (
        (["--ca", str(certs.client_key)], f"--ca {certs.client_key} holds no CA certificate"),
        (
            ["--cert", str(certs.client_cert), "--key", str(certs.server_key)],
            "cannot be loaded as a certificate",
        ),
        (
            ["--cert", str(certs.client_key), "--key", str(certs.client_cert)],
            "cannot be loaded as a certificate",
        ),
    ):
        assert cli_replay.main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    # what gRPC's TLS takes passes: a 1024-bit client key (OpenSSL's default level refuses it)
    openssl = shutil.which("openssl")
    if openssl is not None:
        run = lambda *a: subprocess.run([openssl, *a], cwd=tmp_path, check=True, capture_output=True)  # noqa: E731
        run(
            "req",
            "-newkey",
            "rsa:1024",
            "-nodes",
            "-keyout",
            "small.key",
            "-out",
            "small.csr",
            "-subj",
            "/CN=s",
        )
        run("x509", "-req", "-in", "small.csr", "-CA", str(certs.ca), "-CAkey", "ca.key", "-set_serial", "9",
            "-days", "2", "-out", "small.pem")  # fmt: skip
        small = [
            "--ca",
            str(certs.ca),
            "--cert",
            str(tmp_path / "small.pem"),
            "--key",
            str(tmp_path / "small.key"),
        ]
        assert cli_replay.main([*base, *small, "--connect-timeout", "0.5"]) == 2
        err = capsys.readouterr().err
        assert "cannot be loaded" not in err and "cannot reach" in err, err  # past the check: no server there
    # a file given as the folder, and an --out in a folder that is a file: each says what it is
    assert cli_replay.main([str(certs.ca), *base[1:]]) == 2
    assert f"{certs.ca} is a file, not a folder" in capsys.readouterr().err
    assert cli_replay.main([*base[:-1], str(certs.ca / "x.jsonl")]) == 2
    assert f"the folder {certs.ca} is a file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:  # argparse's own error, status 2
        cli_replay.main([*base, "--intensity-scale", "0"])
    assert exited.value.code == 2 and "--intensity-scale" in capsys.readouterr().err


def test_backoff_grows_to_its_cap_with_jitter() -> None:
    import random

    backoff = replay.Backoff(initial_s=0.1, max_s=1.0, multiplier=2.0, jitter=0.5)
    rng = random.Random(1)
    delays = [[backoff.delay(attempt, rng) for _ in range(200)] for attempt in range(8)]
    for attempt, draws in enumerate(delays):
        cap = min(1.0, 0.1 * 2**attempt)
        assert all(0.5 * cap <= d <= cap for d in draws)
        assert max(draws) - min(draws) > 0.3 * cap  # spread, so clients do not return in step


@pytest.mark.parametrize(
    ("tty", "every_s", "expected_s"), [(True, None, 1.0), (False, None, 10.0), (False, 2.5, 2.5)]
)
def test_progress_interval_by_where_it_goes(tty: bool, every_s: float | None, expected_s: float) -> None:
    """A terminal gets its one line rewritten every second; a log a new line every 10 s (or as asked),
    so an hours-long replay does not fill it; the line says what was answered."""
    now = [0.0]
    stream = FakeStream(tty)
    progress = replay._Progress(stream, True, every_s, clock=lambda: now[0])
    summary = replay.ReplaySummary(target="t")
    lines_at = []
    for k in range(1, 201):  # 200 frames, 0.1 s apart: 20 s
        now[0] = k * 0.1
        summary.answered = k
        before = stream.getvalue()
        progress.frame(summary, 5.0)
        if stream.getvalue() != before:
            lines_at.append(round(now[0], 1))
    progress.close()
    steps = np.diff([0.0, *lines_at])
    assert len(lines_at) == int(20 // expected_s) and np.all(steps >= expected_s - 1e-9), lines_at
    text = stream.getvalue()
    assert ("\r" in text) == tty and text.endswith("\n")
    assert "200 answered" in text and "latency p50 5 ms" in text


def test_a_warning_on_a_terminal_gets_its_own_line_and_the_progress_line_comes_back() -> None:
    """Warnings were written onto the end of the rewritten progress line ("...errors 0   lasernet replay:
    skipping ...")."""
    now = [0.0]
    stream = FakeStream(True)
    progress = replay._Progress(stream, True, 1.0, clock=lambda: now[0])
    summary = replay.ReplaySummary(target="t", answered=3)
    now[0] = 2.0
    progress.frame(summary, 5.0)
    drawn = stream.getvalue().split("\r\x1b[K")[-1]
    assert drawn.startswith("replay: 3 answered")
    progress.message("lasernet replay: skipping x.bin: truncated")
    progress.close()
    text = stream.getvalue()
    assert "\r\x1b[Klasernet replay: skipping x.bin: truncated\n" + drawn + "\n" in text
    assert text.endswith(drawn + "\n") and not text.endswith("\n\n")  # no stray empty line at the end


def test_progress_goes_on_while_the_replay_waits_for_the_server() -> None:
    """While reconnecting nothing was printed until a frame was answered again (12 s of silence with
    --progress-every 1, up to --reconnect-timeout by default)."""
    now = [0.0]
    stream = FakeStream(False)
    progress = replay._Progress(stream, True, 1.0, clock=lambda: now[0])
    for k in range(1, 41):  # 10 s of reconnecting, told every quarter second
        now[0] = k * 0.25
        progress.waiting(f"reconnecting: {now[0]:.0f} s into the outage")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and all(line.startswith("replay: reconnecting:") for line in lines)


def test_quiet_progress_writes_nothing() -> None:
    stream = FakeStream(False)
    progress = replay._Progress(stream, False, clock=lambda: 1e9)
    progress.frame(replay.ReplaySummary(target="t"), 1.0)
    progress.close()
    assert stream.getvalue() == ""


@pytest.mark.parametrize(
    ("field", "value"),
    [("rate_hz", 0.0), ("rate_hz", float("nan")), ("progress_every_s", 0), ("connect_timeout_s", None),
     ("reconnect_timeout_s", float("inf")), ("max_frames", 0), ("max_frames", 2.5),
     ("intensity_scale", 0.0), ("intensity_scale", float("nan")),
     # a bad layout skipped every file as unreadable
     ("fields", "x,y,z,intensity,ring"), ("fields", ("x", "y")),
     ("fields", ("x", "y", "z", "intensity", "x"))],
)  # fmt: skip
def test_replay_config_refuses_what_the_flags_refuse(tmp_path: Path, field: str, value: object) -> None:
    """The Python API checks what the CLI checks: a zero interval would print a line per frame."""
    with pytest.raises(ValueError, match=field):
        replay.ReplayConfig(
            directory=tmp_path, target="127.0.0.1:1", out=tmp_path / "x.jsonl", **{field: value}
        )
    replay.ReplayConfig(
        directory=tmp_path, target="127.0.0.1:1", out=tmp_path / "x.jsonl"
    )  # the defaults pass
    replay.ReplayConfig(
        directory=tmp_path,
        target="127.0.0.1:1",
        out=tmp_path / "x.jsonl",
        rate_hz=np.float32(10),
        max_frames=np.int64(3),
    )  # numpy numbers are numbers
