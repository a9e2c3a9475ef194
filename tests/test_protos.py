"""The committed gRPC stubs are exactly what protos/generate.py makes from the .proto files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_committed_stubs_match_the_proto():
    pytest.importorskip("grpc_tools", reason="generating stubs needs grpcio-tools (the dev extra)")
    result = subprocess.run(
        [sys.executable, str(ROOT / "protos" / "generate.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


def test_check_detects_a_stale_stub(tmp_path, monkeypatch):
    pytest.importorskip("grpc_tools", reason="generating stubs needs grpcio-tools (the dev extra)")
    sys.path.insert(0, str(ROOT / "protos"))
    try:
        import generate
    finally:
        sys.path.remove(str(ROOT / "protos"))
    for name in ("detector_pb2.py", "detector_pb2.pyi", "detector_pb2_grpc.py"):
        (tmp_path / name).write_bytes((generate.OUT / name).read_bytes())
    (tmp_path / "detector_pb2.py").write_text("# edited by hand\n")
    monkeypatch.setattr(generate, "OUT", tmp_path)
    assert generate.main(["--check"]) == 1


def test_stubs_import_inside_the_service_package():
    from service.protos import detector_pb2, detector_pb2_grpc

    request = detector_pb2.DetectRequest(frame_id="f", points=b"\0" * 16)
    assert detector_pb2.DetectRequest.FromString(request.SerializeToString()) == request
    assert hasattr(detector_pb2_grpc, "DetectorStub")
    assert detector_pb2.DESCRIPTOR.package == "lasernet.v1"


def test_the_proto_names_every_error_type_a_refusal_carries():
    """A client switching on "lasernet-error-type" learns its values from the proto: the server sent
    "client_timeout", which the list left out. Every outcome but a success, a stream frame's DROPPED and a
    call the client cancelled (nobody reads its status) is a refusal's."""
    import re

    from service.metrics import OUTCOMES

    text = " ".join((ROOT / "protos" / "lasernet" / "v1" / "detector.proto").read_text().split())
    listed = re.search(r'"lasernet-error-type" \(the outcome: (.*?)\) and, when a retry', text)
    assert listed is not None
    named = set(re.findall(r'"([a-z_]+)"', listed.group(1)))
    assert named == set(OUTCOMES) - {"ok", "dropped", "cancelled"}
