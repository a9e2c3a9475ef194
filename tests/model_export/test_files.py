"""model_export.files.replacing: an output is replaced whole, or left as it was with no temporary file."""

from __future__ import annotations

import pytest

from model_export.files import replacing


def test_a_finished_write_replaces_the_file_and_a_failed_one_leaves_it(tmp_path) -> None:
    target = tmp_path / "model.onnx"
    target.write_bytes(b"old")
    with replacing(target) as temporary:
        assert temporary.parent == tmp_path and temporary != target
        temporary.write_bytes(b"new")
        assert target.read_bytes() == b"old"  # not before the block ends
    assert target.read_bytes() == b"new"
    for failure in (RuntimeError("disk full"), KeyboardInterrupt()):
        with pytest.raises(type(failure)):
            with replacing(target) as temporary:
                temporary.write_bytes(b"half")
                raise failure
        assert target.read_bytes() == b"new"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]
