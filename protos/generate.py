"""Generate the Python gRPC stubs of ``protos/lasernet/v1/*.proto`` into ``service/protos/``.

The one way stubs are made; they are committed (so a serving install needs no code generator) and never
edited by hand. ``--check`` regenerates into a temporary folder and fails when the committed stubs differ
(a test runs it), so a proto change without regenerated stubs cannot land.

grpc_tools writes imports that follow the proto's package path (``from lasernet.v1 import detector_pb2``);
the stubs live inside the ``service`` package instead, so that one import line is rewritten.

Usage: ``python protos/generate.py [--check]`` (from any folder; needs the dev extra's grpcio-tools).
"""

from __future__ import annotations

import argparse
import filecmp
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "protos"
OUT = ROOT / "service" / "protos"
PROTOS = ("lasernet/v1/detector.proto",)
_IMPORT = re.compile(r"^from lasernet\.v1 import (\w+_pb2)", re.MULTILINE)


def generate(out: Path) -> list[Path]:
    """Run protoc for every proto into ``out``; returns the files written."""
    from grpc_tools import protoc  # dev extra only: a serving install never generates

    include = Path(protoc.__file__).parent / "_proto"  # google/protobuf/*.proto shipped with grpc_tools
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *PROTOS,
        ]
        if protoc.main(args) != 0:
            raise SystemExit(f"protoc failed on {', '.join(PROTOS)}")
        written = []
        out.mkdir(parents=True, exist_ok=True)
        for proto in PROTOS:
            stem = Path(proto).with_suffix("")
            for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
                source = Path(tmp) / f"{stem}{suffix}"
                text = _IMPORT.sub(r"from service.protos import \1", source.read_text())
                target = out / f"{stem.name}{suffix}"
                target.write_text(text)
                written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if the committed stubs are out of date")
    args = parser.parse_args(argv)
    if not args.check:
        for path in generate(OUT):
            print(f"wrote {path.relative_to(ROOT)}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        stale = [
            path.name
            for path in generate(Path(tmp))
            if not (OUT / path.name).is_file() or not filecmp.cmp(path, OUT / path.name, shallow=False)
        ]
    if stale:
        names = ", ".join(stale)
        print(f"stale gRPC stubs in {OUT}: {names}; run `python protos/generate.py`", file=sys.stderr)
        return 1
    print("gRPC stubs are up to date")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
