"""`benchmarks/grpc_memory.py`: its frames are the size they say, valid sweeps of distinct points, and its
command runs a real server and reports a row per configuration."""

from __future__ import annotations

import numpy as np
import pytest

from service.protos import detector_pb2
from tests.benchmark_scripts import benchmark_script


@pytest.fixture(scope="module")
def memory():
    with benchmark_script("grpc_memory") as module:
        yield module


def test_frames_fill_their_size_with_the_sweep_tiled_and_jittered(memory, rng):
    sweep = rng.uniform(-50, 50, (1000, 4)).astype(np.float32)
    size = 100_000
    points = memory.frame_points(sweep, size)
    request = detector_pb2.DetectRequest(frame_id="f", points=points.tobytes())
    assert size - 16 - memory.REQUEST_OVERHEAD < request.ByteSize() <= size
    np.testing.assert_array_equal(points[: len(sweep)], sweep)
    copies = points[len(sweep) :].reshape(-1, 4)
    originals = np.tile(sweep, (len(points) // len(sweep) + 1, 1))[len(sweep) : len(points)]
    offset = np.abs(copies[:, :3] - originals[:, :3])
    assert offset.max() <= 0.02 + 1e-5 and (offset > 0).any(axis=1).all()  # moved, by at most 2 cm
    np.testing.assert_array_equal(copies[:, 3], originals[:, 3])  # intensities kept
    np.testing.assert_array_equal(memory.frame_points(sweep, 16 * 10 + memory.REQUEST_OVERHEAD), sweep[:10])
    with pytest.raises(ValueError, match="holds no point"):
        memory.frame_points(sweep, memory.REQUEST_OVERHEAD)


def test_the_command_measures_a_real_server(memory, kitti_bins, capsys):
    argv = ["--sweep", str(kitti_bins[0]), "--streams", "2", "--frame-mib", "0.5", "--seconds", "1"]
    assert memory.main([*argv, "--rounds", "1", "--policies", "queue"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| queue |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:10] == ["queue", "tuned", "default", "off", "off", "off", "2", "0", "2", "0.50"]
    assert float(cells[10]) > 0  # the unary latency of the real sweep
    assert cells[11] == "—"  # no --delay-ms: the delayed link was not measured, and says so
    # the kernel's peak RSS, which no spike between two samples escapes, is at least the sampled peak
    assert float(cells[14]) >= float(cells[13]) >= float(cells[12]) > 0
    assert "OK " in cells[-1]  # frames were detected while the streams ran


def test_flip_averaging_is_a_configuration_the_server_runs(memory, kitti_bins, capsys):
    """--flip-average off,on: two servers, the second with LASERNET_FLIP_AVERAGE, each row saying what its
    server reported running (the script stops if a server runs something else than asked)."""
    argv = ["--sweep", str(kitti_bins[0]), "--streams", "1", "--frame-mib", "0.5", "--seconds", "0.5"]
    assert memory.main([*argv, "--rounds", "1", "--policies", "queue", "--flip-average", "off,on"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| queue |")]
    assert [[c.strip() for c in row.strip("|").split("|")][4] for row in rows] == ["off", "on"]
    with pytest.raises(SystemExit) as exit_info:
        memory.main([*argv, "--flip-average", "maybe"])
    assert exit_info.value.code == 2 and "--flip-average takes off and/or on" in capsys.readouterr().err


def test_surround_is_a_configuration_the_server_runs(memory, kitti_bins, capsys):
    """--surround off,on: two servers, the second with LASERNET_SURROUND, each row saying what its server
    reported running."""
    argv = ["--sweep", str(kitti_bins[0]), "--streams", "1", "--frame-mib", "0.5", "--seconds", "0.5"]
    assert memory.main([*argv, "--rounds", "1", "--policies", "queue", "--surround", "off,on"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| queue |")]
    assert [[c.strip() for c in row.strip("|").split("|")][5] for row in rows] == ["off", "on"]
    with pytest.raises(SystemExit) as exit_info:
        memory.main([*argv, "--surround", "maybe"])
    assert exit_info.value.code == 2 and "--surround takes off and/or on" in capsys.readouterr().err


def test_a_run_that_loads_nothing_is_refused(memory, kitti_bins, capsys):
    with pytest.raises(SystemExit) as exit_info:
        memory.main(["--sweep", str(kitti_bins[0]), "--streams", "0", "--rest-uploads", "0,8"])
    assert exit_info.value.code == 2
    assert "--streams 0 with --rest-uploads 0 loads nothing" in capsys.readouterr().err


def test_held_rest_bodies_load_the_same_server_and_are_answered(memory, kitti_bins, capsys):
    argv = ["--sweep", str(kitti_bins[0]), "--streams", "1", "--frame-mib", "0.5", "--seconds", "1.5"]
    argv += ["--rest-uploads", "0,2", "--hold-s", "0.3", "--env", "LASERNET_MAX_BODY_BYTES=2097152"]
    # one body slot for the two clients: the second is answered 503 before its body is read, and counted
    argv += ["--env", "LASERNET_MAX_UPLOADS=1"]
    assert memory.main([*argv, "--rounds", "1", "--policies", "queue"]) == 0  # 0: no client failed
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| queue |")]
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    assert [c[7] for c in cells] == ["0", "2"]
    assert "REST" not in cells[0][-1] and "OK " in cells[0][-1]
    # each held body was answered, none lost: the bodies are zeros of more rows than max_points, so 400 once
    # decoded, or 503 while the stream held the detection slots
    answers = dict(item.rsplit(" ", 1) for item in cells[1][-1].split(", "))
    rest = {key for key in answers if key.startswith("REST ")}
    assert rest and rest <= {"REST 400", "REST 503"}, answers
    assert "OK" in answers
    # the bound counts the held bodies: the stream's frames plus 2 × 2 MiB
    assert float(cells[1][-3]) == pytest.approx(float(cells[0][-3]) + 4, abs=0.01)


def test_the_delay_proxy_delays_each_way_and_keeps_every_byte(memory, rng):
    import socket
    import threading
    import time

    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def echo() -> None:
        connection, _ = listener.accept()
        with connection:
            while data := connection.recv(1 << 16):
                connection.sendall(data)

    threading.Thread(target=echo, daemon=True).start()
    payload = rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes()
    with (
        memory.DelayProxy(port, 0.05) as proxy,
        socket.create_connection(("127.0.0.1", proxy.port)) as client,
    ):
        begin = time.monotonic()
        client.sendall(payload)
        received = bytearray()
        while len(received) < len(payload):
            received += client.recv(1 << 16)
        elapsed = time.monotonic() - begin
    listener.close()
    assert bytes(received) == payload
    assert elapsed >= 0.1  # there and back, 50 ms each way
