"""Files a user may already have, written whole or not at all; files a user gives, read within a bound.

``write_atomic`` (and ``replacing``, for writers that want a path: Pillow, gzip, a subprocess) write to a
temporary file beside the target, fsync it and rename it over the target only when it is complete, so a
full disk, ``ulimit -f``, a kill or an exception leaves the old file as it was (and no temporary behind,
unless the process was killed outright). The rename is atomic because the temporary is in the target's
own folder, on the same file system.

``read_user_file`` refuses what is not a regular file (a folder, ``/dev/zero``, a FIFO: opened without
blocking, so a pipe with no writer can't hang us) and anything larger than the caller's stated bound,
before reading it. Both raise ``UserFileError`` naming the option or field and the path.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from hsgon_local.types.errors import HsgonInputError

MIB = 1024 * 1024


class UserFileError(HsgonInputError):
    """A file the user named that we can't read or write as asked (not a regular file, too large, unwritable)."""


@contextmanager
def replacing(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A fresh temporary path beside ``path``; when the block ends without an error its file is flushed to disk
    and renamed over ``path``, otherwise removed. A target that exists keeps its permission bits."""
    target = Path(path)
    folder = target.parent
    folder.mkdir(parents=True, exist_ok=True)
    # hidden, unique, and ending in the target's own suffix (a converter or Pillow may go by it)
    temporary = folder / f".{target.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{target.suffix}"
    os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # the umask applies, as for open()
    try:
        if target.exists():
            os.chmod(temporary, stat.S_IMODE(target.stat().st_mode))
        yield temporary
        _fsync(temporary)
        os.replace(temporary, target)
    except OSError as exc:
        temporary.unlink(missing_ok=True)
        if exc.filename is None or exc.filename == str(temporary):  # name the file the user knows
            raise OSError(exc.errno, exc.strerror, str(target)) from exc
        raise
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _fsync_folder(folder)


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Write a whole file or nothing (text is written as UTF-8)."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with replacing(path) as temporary, open(temporary, "wb") as handle:
        handle.write(payload)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable; best effort (some file systems refuse to fsync a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_writable_folder(folder: str | os.PathLike[str], what: str) -> Path:
    """A folder files can be made in (created later if absent): its nearest existing ancestor must be a folder this
    process may write, not a file, a read-only mount or a system folder. ``what`` names it (``--folder``)."""
    folder = Path(folder).expanduser()
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UserFileError(f"{what} {folder}: {existing} is a file, so the folder can't be made")
    if str(existing.resolve()).startswith(("/proc", "/sys")) or not os.access(existing, os.W_OK | os.X_OK):
        raise UserFileError(f"{what} {folder}: can't write in {existing} (permission denied, a read-only file system or "
                            "a system folder)")
    return folder


def describe_size(n: int) -> str:
    return f"{n / MIB:.0f} MiB" if n >= MIB else f"{n / 1024:.0f} kB" if n >= 1024 else f"{n} bytes"


def open_user_file(path: str | os.PathLike[str], limit_bytes: int, what: str) -> BinaryIO:
    """A regular file of at most ``limit_bytes``, open for reading in binary; ``what`` names it in errors
    (``--config``, ``results file``). Devices, FIFOs, sockets and folders are refused before a byte is read."""
    path = Path(path).expanduser()
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except IsADirectoryError:
        raise UserFileError(f"{what} {path} is a directory; give a file") from None
    except OSError as exc:
        raise UserFileError(f"{what} {path}: can't read it ({exc.strerror or exc})") from None
    info = os.fstat(fd)
    try:
        check_regular(info, path, what)
        if info.st_size > limit_bytes:
            raise too_large(path, what, info.st_size, limit_bytes)
    except UserFileError:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def read_user_file(path: str | os.PathLike[str], limit_bytes: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit_bytes`` (see ``open_user_file``)."""
    path = Path(path).expanduser()
    with open_user_file(path, limit_bytes, what) as handle:
        try:
            data = handle.read(limit_bytes + 1)
        except OSError as exc:
            raise UserFileError(f"{what} {path}: can't read it ({exc.strerror or exc})") from None
    if len(data) > limit_bytes:  # it grew while we read
        raise too_large(path, what, len(data), limit_bytes)
    return data


def read_user_data(path: str | os.PathLike[str], limit_bytes: int, what: str) -> bytes:
    """``read_user_file``, gunzipped when the name ends in ``.gz``; the bound holds for the unpacked bytes too (a
    small archive of zeros can unpack to any size)."""
    path = Path(path).expanduser()
    if not path.name.endswith(".gz"):
        return read_user_file(path, limit_bytes, what)
    import gzip
    import io
    import zlib

    packed = read_user_file(path, limit_bytes, what)
    try:
        with gzip.GzipFile(fileobj=io.BytesIO(packed)) as unpacking:
            data = unpacking.read(limit_bytes + 1)
    except (OSError, EOFError, zlib.error) as exc:
        raise UserFileError(f"{what} {path} is not a readable gzip file ({exc})") from None
    if len(data) > limit_bytes:
        raise UserFileError(f"{what} {path} unpacks to more than the {describe_size(limit_bytes)} this reads; is it the "
                            "right file?")
    return data


def read_user_text(path: str | os.PathLike[str], limit_bytes: int, what: str) -> str:
    """``read_user_file`` decoded as UTF-8; other bytes are an error naming the file."""
    data = read_user_file(path, limit_bytes, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserFileError(f"{what} {Path(path).expanduser()} is not UTF-8 text (byte {exc.start})") from None


def read_user_json(path: str | os.PathLike[str], limit_bytes: int, what: str) -> Any:
    """``read_user_data`` (gunzipped when the name ends in ``.gz``) parsed as UTF-8 JSON; bytes that aren't are a
    ``UserFileError`` naming the file and where the first error is."""
    path = Path(path).expanduser()
    data = read_user_data(path, limit_bytes, what)
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise UserFileError(f"{what} {path}: not a UTF-8 JSON file (byte {exc.start}; a gzipped one must be named "
                            "*.gz)") from None
    except json.JSONDecodeError as exc:
        raise UserFileError(f"{what} {path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None


def check_regular(info: os.stat_result, path: Path, what: str) -> None:
    if stat.S_ISDIR(info.st_mode):
        raise UserFileError(f"{what} {path} is a directory; give a file")
    if not stat.S_ISREG(info.st_mode):
        kind = ("a character device" if stat.S_ISCHR(info.st_mode) else "a block device" if stat.S_ISBLK(info.st_mode)
                else "a FIFO (named pipe)" if stat.S_ISFIFO(info.st_mode) else "a socket" if stat.S_ISSOCK(info.st_mode)
                else "not a regular file")
        raise UserFileError(f"{what} {path} is {kind}, not a regular file; give a file")


def too_large(path: Path, what: str, size: int, limit_bytes: int) -> UserFileError:
    return UserFileError(f"{what} {path} is {describe_size(size)}, over the {describe_size(limit_bytes)} this "
                         "reads; is it the right file?")
