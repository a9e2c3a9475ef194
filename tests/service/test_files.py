"""service.files: outputs written through a link to the file it names, straight into a device or a pipe, and
refused before any work when they cannot be written."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

import pytest

from service.errors import LaserNetError
from service.files import check_output_file, replacing


def test_a_link_is_followed_and_stays_a_link(tmp_path) -> None:
    """The link was replaced by a file and the file it named kept its old bytes."""
    real = tmp_path / "real" / "out.json"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    check_output_file(link, "--json")
    with replacing(link) as temporary:
        assert temporary.parent == real.parent  # beside the file it replaces: one file system
        temporary.write_text("new")
    assert link.is_symlink() and real.read_text() == "new"
    assert sorted(p.name for p in real.parent.iterdir()) == ["out.json"]
    dangling = tmp_path / "dangling.json"  # a link to a file not there yet: the file is made
    dangling.symlink_to(tmp_path / "real" / "made.json")
    with replacing(dangling) as temporary:
        temporary.write_text("made")
    assert dangling.is_symlink() and (tmp_path / "real" / "made.json").read_text() == "made"


def test_a_device_or_a_pipe_is_written_straight(tmp_path) -> None:
    """Renaming NAME.tmp over /dev/null replaced the device node with a regular file."""
    check_output_file("/dev/null", "--json")
    with replacing("/dev/null") as path:
        assert str(path) == "/dev/null"
        path.write_text("gone")
    assert not os.path.isfile("/dev/null")
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(pipe.read_bytes()))
    reader.start()
    with replacing(pipe) as path:
        path.write_bytes(b"through the pipe")
    reader.join(10)
    assert got == [b"through the pipe"] and not (tmp_path / "pipe.tmp").exists()


def test_a_process_stream_is_written_straight() -> None:
    """``--json /dev/stdout`` into a pipe: /dev/stdout resolves to /proc/PID/fd/pipe:[N], a path that is
    no file, and NAME.tmp beside it failed ("No such file or directory")."""
    read, write = os.pipe()
    try:
        path = f"/proc/self/fd/{write}"
        check_output_file(path, "--json")
        with replacing(path) as target:
            assert str(target) == path
            target.write_bytes(b"to the reader")
        assert os.read(read, 100) == b"to the reader"
    finally:
        os.close(read)
        os.close(write)


def test_a_regular_file_under_dev_shm_is_replaced_as_any() -> None:
    """Every path under /dev was written straight: /dev/shm's regular files lost their atomic replace (a
    failed write left half a file), and the check that an output is not an input."""
    import tempfile

    folder = Path(tempfile.mkdtemp(dir="/dev/shm"))
    try:
        target = folder / "model.onnx"
        target.write_bytes(b"whole")
        with pytest.raises(RuntimeError):
            with replacing(target) as temporary:
                assert temporary != target
                temporary.write_bytes(b"HALF")
                raise RuntimeError("interrupted")
        assert target.read_bytes() == b"whole"
        with pytest.raises(LaserNetError, match="one of this command's inputs"):
            check_output_file(target, "--out", inputs=[target])
        with pytest.raises(LaserNetError, match="does not exist"):
            check_output_file(folder / "nope" / "x.json", "--out")
    finally:
        shutil.rmtree(folder)


def test_outputs_that_cannot_be_written_are_refused_before_any_work(tmp_path) -> None:
    with pytest.raises(LaserNetError, match="is a directory"):
        check_output_file(tmp_path, "--out")
    with pytest.raises(LaserNetError, match="does not exist"):
        check_output_file(tmp_path / "nope" / "x.json", "--out")
    (tmp_path / "file").write_text("x")
    with pytest.raises(LaserNetError, match="is a file"):
        check_output_file(tmp_path / "file" / "x.json", "--out")
    link = tmp_path / "to_nowhere.json"
    link.symlink_to(tmp_path / "missing" / "x.json")  # the link's folder is there, its target's is not
    with pytest.raises(LaserNetError, match="does not exist"):
        check_output_file(link, "--out")


def test_an_empty_output_path_is_said_to_be_empty() -> None:
    """``--json ''``: Path("") is ".", and the refusal said "--json . is a directory"."""
    from service.errors import LaserNetError

    with pytest.raises(LaserNetError, match="--json is an empty path; name the file to write"):
        check_output_file("", "--json")
