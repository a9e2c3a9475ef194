"""Coverage-guided fuzzing of the byte decoders a client reaches, with atheris (libFuzzer for Python).

One target per decoder; each feeds the fuzzer's bytes to the real code path and checks the one property
every decoder promises: a valid sweep, or :class:`~service.errors.InvalidSweepError` with a message
(HTTP 4xx / gRPC INVALID_ARGUMENT). Any other exception is a crash (libFuzzer stops, prints the traceback
and writes the input as ``crash-*``); an input slower than ``-timeout`` seconds is a hang.

Targets: ``octet-stream`` (packed float32 rows; the first byte picks the ``fields`` layout, the second the
intensity scale), ``npy``, ``json`` (``DetectionEngine.decode`` with each media type), ``pcd``
(``parse_pcd`` on the bytes and ``read_sweep`` on a file holding them, which must agree) and
``detect-request`` (the gRPC server's request deserializer, the servicer's checks of a request before it
takes a detection slot, score floors included, then the decode of its points).

Usage (fuzz/README.md has more)::

    python fuzz/fuzz_decoders.py --write-seeds /tmp/lasernet-corpus
    python fuzz/fuzz_decoders.py --target npy /tmp/lasernet-corpus/npy -max_total_time=120

Arguments other than ``--target``, ``--write-seeds``, ``--engine``, ``--model`` and ``--seconds`` go to
libFuzzer. Without atheris (it has no wheels for every Python) ``--engine hypothesis`` first runs each
input file named (a crash file, or the files of a corpus folder, which also become seeds to mutate), then
the targets on inputs from Hypothesis for ``--seconds``, through ``fuzz_one_input`` (random and mutated
seed bytes, no coverage).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import random
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

TARGETS = ("octet-stream", "npy", "json", "pcd", "detect-request")
#: The fields layouts the octet-stream target picks from with its first byte (valid and not).
LAYOUTS: tuple[tuple[str, ...] | None, ...] = (
    None,
    ("x", "y", "z", "intensity", "ring"),
    ("ring", "intensity", "z", "y", "x"),
    ("x", "y", "z"),
    ("x", "y", "z", "intensity", "intensity"),
    ("x", "y", "z", "intensity", "colour"),
)
SCALES = (1.0, 255.0, 0.0, -1.0, math.nan, math.inf, 1e-30)


def _load(instrument: bool, *, model: Path | None = None) -> dict[str, object]:
    """Import the code under test, instrumented for coverage when fuzzing with atheris.

    model: an ONNX model to load (the shipped one if None) for the ``detect-request`` target, whose checks
    need the model's classes (a request's score floors name them); the other targets load none.
    """
    context = contextlib.nullcontext()
    if instrument:
        import atheris

        # Only the project's own modules: instrumenting numpy's or protobuf's Python would slow every run.
        context = atheris.instrument_imports(include=["service"])
    with context:
        from service import errors, pcd, sweep
        from service.engine import DetectionEngine, outcome_of
        from service.grpc_server import _DetectorServicer, _MalformedRequest, _parse_request
        from service.settings import ServiceSettings
    settings = ServiceSettings(max_points=50_000, model=model)
    engine = DetectionEngine(settings)
    return {
        "errors": errors,
        "pcd": pcd,
        "sweep": sweep,
        "outcome_of": outcome_of,
        "engine": engine,
        # built lazily by the detect-request target: loading a model takes seconds
        "servicer": lambda: _DetectorServicer(engine, settings),
        "malformed": _MalformedRequest,
        "parse_request": _parse_request,
    }


def make_target(name: str, code: dict[str, object]) -> Callable[[bytes], None]:
    """The one-input function of target ``name`` (raises on a property violation)."""
    errors, sweep_module, pcd = code["errors"], code["sweep"], code["pcd"]
    engine = code["engine"]
    invalid = errors.InvalidSweepError  # type: ignore[attr-defined]
    max_points = engine.settings.max_points  # type: ignore[attr-defined]

    def check_sweep(sweep: object) -> None:
        import numpy as np

        points = sweep.points  # type: ignore[attr-defined]
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
        assert points.shape[0] <= max_points and np.isfinite(points).all()
        assert (np.abs(points[:, :3]) <= sweep_module.MAX_COORDINATE).all()  # type: ignore[attr-defined]
        assert ((points[:, 3] >= 0) & (points[:, 3] <= 1)).all()
        ring = sweep.ring  # type: ignore[attr-defined]
        assert ring is None or (ring.dtype == np.int16 and ring.shape == (points.shape[0],))

    def refused(exc: BaseException) -> None:
        assert code["outcome_of"](exc) == "invalid_argument", exc  # type: ignore[operator]
        assert str(exc).strip() and len(str(exc)) < 2000, f"bad message: {str(exc)[:200]!r}"

    def decode(data: bytes, **kwargs: object) -> None:
        try:
            decoded = engine.decode(data, **kwargs)  # type: ignore[attr-defined]
        except invalid as exc:
            refused(exc)
            return
        check_sweep(decoded.sweep)
        assert decoded.sweep.num_points > 0

    if name == "octet-stream":

        def one_input(data: bytes) -> None:
            if len(data) < 2:
                return
            layout, scale = LAYOUTS[data[0] % len(LAYOUTS)], SCALES[data[1] % len(SCALES)]
            decode(data[2:], media_type="application/octet-stream", fields=layout, intensity_scale=scale)

    elif name in ("npy", "json"):
        media_type = "application/x-npy" if name == "npy" else "application/json"

        def one_input(data: bytes) -> None:
            decode(data, media_type=media_type)

    elif name == "pcd":
        folder = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
        path = folder / f"lasernet-fuzz-{os.getpid()}.pcd"

        def one_input(data: bytes) -> None:
            outcomes = []
            try:
                path.write_bytes(data)
                for read in (
                    lambda: pcd.parse_pcd(data, max_points=max_points),  # type: ignore[attr-defined]
                    lambda: sweep_module.read_sweep(path, max_points=max_points),  # type: ignore[attr-defined]
                ):
                    try:
                        sweep = read()
                    except invalid as exc:
                        refused(exc)
                        outcomes.append(None)
                        continue
                    check_sweep(sweep)
                    outcomes.append(sweep.points.tobytes())
            finally:
                # Removed after every input, not at exit: libFuzzer ends the process without running
                # Python's exit handlers, which left one file per run in /dev/shm.
                path.unlink(missing_ok=True)
            assert outcomes[0] == outcomes[1], "parse_pcd and read_sweep disagree"

    elif name == "detect-request":
        parse, malformed = code["parse_request"], code["malformed"]
        engine.load()  # type: ignore[attr-defined]
        servicer = code["servicer"]()  # type: ignore[operator]

        def one_input(data: bytes) -> None:
            request = parse(data)  # type: ignore[operator]
            if isinstance(request, malformed):  # type: ignore[arg-type]
                assert request.problem  # answered INVALID_ARGUMENT with it
            try:
                # What Detect and StreamDetect run before a detection slot is taken (frame id, ring
                # method, score floors, intensity scale, fields and the length of points) ...
                servicer._check(request)
            except invalid as exc:
                refused(exc)
                return
            # ... then inside it, as the servicer's _run does.
            decode(
                request.points,
                fields=list(request.fields) or None,
                intensity_scale=request.intensity_scale or 1.0,
                max_bytes=None,
            )

    else:
        raise ValueError(f"unknown target {name!r}; one of {', '.join(TARGETS)}")
    return one_input


def seeds(name: str) -> list[bytes]:
    """Valid inputs of target ``name`` for the fuzzer to start from (mutations of them get deep quickly)."""
    import numpy as np

    from service.pcd import write_pcd
    from service.protos import detector_pb2 as pb
    from service.sweep import Sweep

    rng = np.random.default_rng(0)
    points = np.column_stack([rng.normal(0, 20, (6, 3)), rng.uniform(0, 1, 6)]).astype("<f4")
    ring = rng.integers(0, 64, 6)
    ringed = np.column_stack([points, ring]).astype("<f4")
    if name == "octet-stream":
        return [b"\0\0" + points.tobytes(), b"\x01\x01" + ringed.tobytes()]
    if name == "npy":
        out = []
        structured = np.zeros(
            3, [("x", "<f4"), ("y", "<f8"), ("z", "<i2"), ("intensity", "u1"), ("ring", "<u2")]
        )
        for array in (points, ringed.astype(">f8"), np.asfortranarray(points), structured):
            buffer = io.BytesIO()
            np.save(buffer, array, allow_pickle=False)
            out.append(buffer.getvalue())
        return out
    if name == "json":
        return [
            json.dumps({"points": points.tolist()}).encode(),
            json.dumps({"points": ringed.tolist(), "frame_id": "f", "timestamp_ns": 1}).encode(),
        ]
    if name == "pcd":
        sweep = Sweep(points=np.ascontiguousarray(points), ring=ring.astype(np.int16))
        return [write_pcd(None, sweep, binary=True), write_pcd(None, sweep, binary=False)]
    if name == "detect-request":
        return [
            pb.DetectRequest(frame_id="f", timestamp_ns=1, points=points.tobytes()).SerializeToString(),
            pb.DetectRequest(
                points=ringed.tobytes(), fields=["x", "y", "z", "intensity", "ring"], intensity_scale=1.0,
                ring_method=pb.RING_METHOD_FIELD,
            ).SerializeToString(),
            # score floors are checked against the model's classes before the points are decoded
            pb.DetectRequest(points=points.tobytes(), min_scores={"vehicle": 0.3}).SerializeToString(),
        ]  # fmt: skip
    raise ValueError(f"unknown target {name!r}")


def _mutate(data: bytes, rnd: random.Random) -> bytes:
    """1-4 random edits (replace, delete a run, insert bytes), as tests/strategies.py's mutated_bytes."""
    out = bytearray(data)
    for _ in range(rnd.randint(1, 4)):
        position = rnd.randint(0, len(out))
        operation = rnd.choice(("replace", "delete", "insert"))
        if operation == "replace" and position < len(out):
            out[position] = rnd.randrange(256)
        elif operation == "delete":
            del out[position : position + rnd.randint(1, 32)]
        else:
            out[position:position] = rnd.randbytes(rnd.randint(1, 16))
    return bytes(out)


def input_files(paths: list[Path]) -> list[Path]:
    """The input files named by ``paths``: a file itself, a folder's files (a corpus), sorted by name.

    Raises:
        FileNotFoundError: a path does not exist.
    """
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files.extend(sorted(child for child in path.iterdir() if child.is_file()))
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such input file or corpus folder")
    return files


def _run_hypothesis(
    one_input: Callable[[bytes], None], name: str, seconds: float, extra_seeds: Sequence[bytes] = ()
) -> int:
    """The fallback without atheris: Hypothesis-driven inputs for ``seconds``; returns the inputs run.

    extra_seeds: more inputs to mutate (a corpus' files) beside the target's own seeds.
    """
    from hypothesis import given, settings
    from hypothesis import strategies as st

    starts = seeds(name) + list(extra_seeds)
    inputs = st.one_of(
        st.binary(max_size=2048),
        st.builds(
            lambda seed, r: _mutate(seed, random.Random(r)), st.sampled_from(starts), st.integers(0, 2**32)
        ),
    )
    runs = 0

    @settings(database=None, deadline=None)
    @given(inputs)
    def test(data: bytes) -> None:
        nonlocal runs
        runs += 1
        one_input(data)

    rnd = random.Random(0)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        # fuzz_one_input turns any bytes into one Hypothesis example (choices drawn from the buffer) and
        # raises the test's exception, if any.
        test.hypothesis.fuzz_one_input(rnd.randbytes(rnd.randint(8, 4096)))
    return runs


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(prog="fuzz_decoders.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", choices=TARGETS, help="the decoder to fuzz")
    parser.add_argument("--write-seeds", metavar="DIR", type=Path, help="write DIR/<target>/seed-* and exit")
    parser.add_argument(
        "--engine", choices=("auto", "atheris", "hypothesis"), default="auto",
        help="auto: atheris when installed, else hypothesis",
    )  # fmt: skip
    parser.add_argument(
        "--seconds", type=float, default=60.0,
        help="run time of the hypothesis engine after the input files named (0: run those only)",
    )  # fmt: skip
    parser.add_argument(
        "--model", type=Path, default=None,
        help="ONNX model of the detect-request target (its classes check score floors); default: shipped",
    )  # fmt: skip
    args, libfuzzer_args = parser.parse_known_args(argv[1:])

    if args.write_seeds is not None:
        for name in TARGETS:
            folder = args.write_seeds / name
            folder.mkdir(parents=True, exist_ok=True)
            for index, data in enumerate(seeds(name)):
                (folder / f"seed-{index}").write_bytes(data)
        print(f"wrote seeds for {', '.join(TARGETS)} under {args.write_seeds}")
        return 0
    if args.target is None:
        parser.error("--target is required (or --write-seeds)")

    engine = args.engine
    if engine == "auto":
        try:
            import atheris
        except ImportError:
            engine = "hypothesis"
        else:
            engine = "atheris"
    if engine == "hypothesis":
        flags = [arg for arg in libfuzzer_args if arg.startswith("-")]
        if flags:
            parser.error(f"{' '.join(flags)}: libFuzzer flags apply to --engine atheris only")
        try:
            files = input_files([Path(arg) for arg in libfuzzer_args])
        except FileNotFoundError as exc:
            parser.error(str(exc))
    code = _load(instrument=engine == "atheris", model=args.model)
    one_input = make_target(args.target, code)
    if engine == "hypothesis":
        start = time.monotonic()
        corpus = []
        for path in files:
            data = path.read_bytes()
            print(f"running {path} ({len(data)} bytes)", flush=True)
            one_input(data)  # a failure raises with its traceback, as libFuzzer's reproduction does
            corpus.append(data)
        runs = _run_hypothesis(one_input, args.target, args.seconds, corpus) if args.seconds > 0 else 0
        print(
            f"hypothesis: {len(files)} input files and {runs} generated inputs of {args.target} "
            f"in {time.monotonic() - start:.0f} s, no failure"
        )
        return 0

    import atheris

    atheris.Setup([argv[0], *libfuzzer_args], one_input)
    atheris.Fuzz()  # runs until a crash or -max_total_time / -runs, then exits the process
    return 0


if __name__ == "__main__":
    sys.exit(main())
