"""Where a model file comes from, checked before anything loads it: one place for every adapter.

A name is looked up in the model registry (``hsgon models list``); anything that looks like a path is a
path. Before a file is handed to a loader it must be a regular, non-empty file, a GGUF must start with
the GGUF magic, and a file the registry knows must have the registry's sha256. Verified digests are kept
in a small cache in the user's cache folder, keyed by path, size and mtime, so a second process does not
hash a 100 MB file again. What this refuses: directories, empty or truncated files, foreign formats,
checksum mismatches: each as a ``ModelFileProblem`` naming the file, the option and the fix.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from hsgon_local.models.locations import sha256_file
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import write_atomic

GGUF_MAGIC = b"GGUF"
CACHE_ENV = "HSGON_CACHE_DIR"


class ModelFileProblem(UserError, ValueError):
    """A model file that can't be loaded; the message names it, the option and the fix."""


def cache_dir() -> Path:
    base = os.environ.get(CACHE_ENV) or os.path.join(os.environ.get("XDG_CACHE_HOME") or "~/.cache", "hsgon")
    return Path(base).expanduser()


def looks_like_path(text: str) -> bool:
    return "/" in text or text.startswith((".", "~")) or Path(text).suffix.lower() in (".gguf", ".onnx", ".pt", ".bin")


def resolve_model(name_or_path: str, role: str, option: str, fmt: str | None = None) -> Path:
    """The checked file behind a registry name or a path (``option`` is the flag or field, for messages)."""
    from hsgon_local.models.registry import load_registry

    if not name_or_path or not name_or_path.strip():
        raise ModelFileProblem(f"{option}: empty model name; give a registry name (`hsgon models list`) or a path")
    if looks_like_path(name_or_path):
        path = Path(name_or_path).expanduser()
        check_file(path, role, option, fmt)
        return path
    registry = load_registry()
    if name_or_path not in registry:
        names = [e.name for e in registry.by_role(role)] or registry.names()
        raise ModelFileProblem(f"{option}: {name_or_path!r} is not a model in the registry nor a path; "
                               f"{role} models: {', '.join(names)}")
    entry = registry.get(name_or_path)
    path = Path(entry.resolve())  # ModelNotFoundError (one line, where to get it) when absent
    check_file(path, role, option, fmt or entry.format)
    if entry.sha256 and not path.is_dir():
        actual = cached_sha256(path)
        if actual != entry.sha256:
            raise ModelFileProblem(f"{option}: {path} is not the registry's {entry.name} (sha256 {actual[:12]}..., "
                                   f"expected {entry.sha256[:12]}...): the file is damaged or replaced; reinstall it "
                                   f"(`hsgon models path {entry.name}` says where it comes from)")
    return path


def check_file(path: Path, role: str, option: str, fmt: str | None = None) -> None:
    if path.is_dir():
        if is_model_folder(path, fmt):
            return
        raise ModelFileProblem(f"{option}: {path} is a directory; give the {role} model file inside it")
    if not path.exists():
        raise ModelFileProblem(f"{option}: {role} model file {path} does not exist (give a file path or a name "
                               "from `hsgon models list`)")
    if not path.is_file():
        raise ModelFileProblem(f"{option}: {path} is not a regular file")
    size = path.stat().st_size
    if size == 0:
        raise ModelFileProblem(f"{option}: {role} model file {path} is empty")
    if (fmt or "").lower() == "gguf" or path.suffix.lower() == ".gguf":
        with open(path, "rb") as handle:
            magic = handle.read(4)
        if magic != GGUF_MAGIC:
            raise ModelFileProblem(f"{option}: {path} is not a GGUF file (it starts with {magic!r}, not b'GGUF'); "
                                   "give a llama.cpp .gguf model")
        if size < 1024:
            raise ModelFileProblem(f"{option}: {path} is only {size} bytes: a truncated GGUF")


FOLDER_FORMATS = ("folder", "dir", "hf", "transformers", "openclip")


def is_model_folder(path: Path, fmt: str | None) -> bool:
    """A transformers / OpenCLIP model is a folder (config plus weights), not one file."""
    if fmt in FOLDER_FORMATS:
        return True
    return (path / "config.json").is_file() or (path / "open_clip_config.json").is_file()


def folder_sha256(path: Path) -> str:
    """A digest of a model folder: every file's relative name and sha256 (each cached like a single file)."""
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith(".")):
        digest.update(f"{file.relative_to(path)}\0{cached_sha256(file)}\n".encode())
    return digest.hexdigest()


def _digest_cache_path() -> Path:
    return cache_dir() / "verified_sha256.json"


def cached_sha256(path: Path) -> str:
    """sha256 of a file, remembered across processes by (absolute path, size, mtime)."""
    stat = path.stat()
    key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}"
    store = _digest_cache_path()
    try:
        known = json.loads(store.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known, dict) and isinstance(known.get(key), str):
        return known[key]
    digest = sha256_file(path)  # the registry's hash, memoised within the process too
    known = known if isinstance(known, dict) else {}
    known[key] = digest
    try:  # best effort: a read-only cache folder only costs the hash next time
        write_atomic(store, json.dumps(known, sort_keys=True))
    except OSError:
        pass
    return digest
