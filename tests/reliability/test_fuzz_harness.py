"""The fuzz harness (fuzz/fuzz_decoders.py) works: each target runs its seeds and mutations of them without
a false alarm, flags a decoder that breaks the property, and the hypothesis engine replays the files it is
given. Long coverage-guided runs stay out of CI; this keeps the harness from rotting between them."""

from __future__ import annotations

import importlib.util
import os
import random
import sys
import tempfile
from pathlib import Path

import pytest

from service.engine import DetectionEngine
from service.errors import InvalidSweepError
from service.protos import detector_pb2 as pb

HARNESS = Path(__file__).resolve().parents[2] / "fuzz" / "fuzz_decoders.py"


@pytest.fixture(scope="module")
def harness():
    spec = importlib.util.spec_from_file_location("fuzz_decoders", HARNESS)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_decoders"] = module  # dataclasses and pickling look the module up by name
    spec.loader.exec_module(module)
    yield module
    del sys.modules["fuzz_decoders"]


@pytest.fixture
def code(harness, tiny_model_path):
    return harness._load(instrument=False, model=tiny_model_path)


@pytest.mark.parametrize("target", ["octet-stream", "npy", "json", "pcd", "detect-request"])
def test_each_target_runs_its_seeds_and_their_mutations(harness, code, target):
    one_input = harness.make_target(target, code)
    starts = harness.seeds(target)
    assert starts
    rnd = random.Random(target)
    for data in starts + [harness._mutate(rnd.choice(starts), rnd) for _ in range(200)] + [b""]:
        one_input(data)  # raises on a decoder answering other than a sweep or an InvalidSweepError


def test_seeds_are_valid_inputs(harness, code):
    # the seeds are where mutations start: a refused seed would start every run at the first check
    engine = code["engine"]
    for data in harness.seeds("npy") + harness.seeds("json"):
        media_type = "application/json" if data.startswith(b"{") else "application/x-npy"
        assert engine.decode(data, media_type=media_type).sweep.num_points > 0


def test_pcd_target_leaves_no_file_behind(harness, code):
    one_input = harness.make_target("pcd", code)
    for data in [*harness.seeds("pcd"), b"not a pcd"]:
        one_input(data)
    folder = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
    assert not (folder / f"lasernet-fuzz-{os.getpid()}.pcd").exists()


def test_a_decoder_breaking_the_property_is_caught(harness, code, monkeypatch):
    one_input = harness.make_target("json", code)
    seed = harness.seeds("json")[0]

    def crash(*args, **kwargs):
        raise ValueError("unexpected")

    monkeypatch.setattr(code["engine"], "decode", crash)
    with pytest.raises(ValueError, match="unexpected"):
        one_input(seed)

    def long_refusal(*args, **kwargs):
        raise InvalidSweepError("x" * 5000)  # a refusal echoing a client's bytes whole

    monkeypatch.setattr(code["engine"], "decode", long_refusal)
    with pytest.raises(AssertionError, match="bad message"):
        one_input(seed)


def test_detect_request_target_runs_the_servicer_checks_before_decoding(harness, code, monkeypatch):
    one_input = harness.make_target("detect-request", code)

    def not_reached(*args, **kwargs):
        raise AssertionError("decoded a request the servicer refuses")

    monkeypatch.setattr(code["engine"], "decode", not_reached)
    points = bytes(16)
    for request in (
        pb.DetectRequest(points=points, min_scores={"no-such-class": 0.5}),
        pb.DetectRequest(points=points, min_scores={"vehicle": -0.5}),
        pb.DetectRequest(points=points, frame_id="x" * 10_000),
        pb.DetectRequest(points=points, intensity_scale=-1.0),
        pb.DetectRequest(points=points, ring_method=99),
        pb.DetectRequest(),
    ):
        one_input(request.SerializeToString())  # refused by _check: decode is never called
    with pytest.raises(AssertionError, match="decoded a request"):
        one_input(pb.DetectRequest(points=points, min_scores={"vehicle": 0.5}).SerializeToString())


def test_hypothesis_engine_replays_the_files_named(harness, tiny_model_path, tmp_path, capsys, monkeypatch):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for index, data in enumerate(harness.seeds("json")):
        (corpus / f"seed-{index}").write_bytes(data)
    single = tmp_path / "crash-0"
    single.write_bytes(b'{"points": [[1, 2, 3, 0.5]]}')
    argv = ["fuzz_decoders.py", "--engine", "hypothesis", "--target", "json", "--seconds", "0"]
    assert harness.main([*argv, str(corpus), str(single)]) == 0
    out = capsys.readouterr().out
    assert f"running {single}" in out and "3 input files and 0 generated inputs" in out

    # a replayed input that breaks the property fails the run with its traceback, as libFuzzer's does
    def crash(self, *args, **kwargs):
        raise ValueError("found it")

    monkeypatch.setattr(DetectionEngine, "decode", crash)
    with pytest.raises(ValueError, match="found it"):
        harness.main([*argv, str(single)])


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["/no/such/file"], "no such input file"), (["-runs=10"], "apply to --engine atheris only")],
)
def test_hypothesis_engine_refuses_what_it_cannot_run(harness, capsys, extra, message):
    with pytest.raises(SystemExit) as exit_info:
        harness.main(["fuzz_decoders.py", "--engine", "hypothesis", "--target", "npy", *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
