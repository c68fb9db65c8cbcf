"""The one atomic writer and the bounded reader of user files (hsgon_local.types.files)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from hsgon_local.types.errors import HsgonInputError
from hsgon_local.types.files import UserFileError, read_user_file, read_user_text, replacing, write_atomic


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "out.json"
    write_atomic(path, "one\n")
    write_atomic(path, b"two\n")
    assert path.read_bytes() == b"two\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.json"]


def test_a_failed_writer_keeps_the_old_file_and_its_mode(tmp_path: Path) -> None:
    path = tmp_path / "picture.png"
    path.write_bytes(b"old")
    path.chmod(0o600)
    with pytest.raises(RuntimeError), replacing(path) as temporary:
        temporary.write_bytes(b"half")
        raise RuntimeError("the writer failed")
    assert path.read_bytes() == b"old" and list(tmp_path.iterdir()) == [path]
    with replacing(path) as temporary:
        assert temporary.suffix == ".png" and temporary.parent == tmp_path
        temporary.write_bytes(b"new")
    assert path.read_bytes() == b"new" and (path.stat().st_mode & 0o777) == 0o600


def test_a_full_disk_keeps_the_old_file(tmp_path: Path) -> None:
    """Under RLIMIT_FSIZE the write fails (EFBIG) and the earlier content is untouched."""
    path = tmp_path / "houses.json"
    path.write_text("the old houses\n")
    code = ("import sys, resource; resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000));"
            "from hsgon_local.types.files import write_atomic; write_atomic(sys.argv[1], b'x' * 100000)")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000)))
    assert done.returncode != 0 and "File too large" in done.stderr
    assert path.read_text() == "the old houses\n" and list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize(("target", "words"), [
    ("/dev/zero", "is a character device, not a regular file"),
    ("DIR", "is a directory"),
    ("FIFO", "is a FIFO"),
    ("MISSING", "can't read it (No such file or directory)"),
])
def test_the_reader_refuses_what_is_not_a_regular_file(target: str, words: str, tmp_path: Path) -> None:
    (tmp_path / "DIR").mkdir()
    os.mkfifo(tmp_path / "FIFO")  # no writer: a blocking open would hang
    path = Path(target) if target.startswith("/") else tmp_path / target
    with pytest.raises(UserFileError, match="--config") as info:
        read_user_file(path, 1000, "--config")
    assert words in str(info.value) and isinstance(info.value, HsgonInputError)


def test_the_reader_states_its_bound(tmp_path: Path) -> None:
    path = tmp_path / "big.toml"
    path.write_bytes(b"a" * 3000)
    assert read_user_file(path, 3000, "--config") == b"a" * 3000
    with pytest.raises(UserFileError, match=r"big.toml is 3 kB, over the 2 kB"):
        read_user_file(path, 2048, "--config")
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(UserFileError, match="is not UTF-8 text"):
        read_user_text(path, 100, "--config")
