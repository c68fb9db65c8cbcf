"""Where model files are: the folders a registry entry may live in, file hashes, and verification.

``hsgon_local.models.registry`` parses the manifest (what each model is and where it comes from); this module
answers where a file is on this machine and whether it is the right one. It reads the environment
(``$HSGON_SHARED``, ``$HSGON_MODELS_DIR``) and the file system; it never downloads anything.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ENV_MODELS_DIR = "HSGON_MODELS_DIR"
ENV_SHARED = "HSGON_SHARED"
DEFAULT_USER_MODELS_DIR = Path("~/.cache/hsgon/models")
REPO_ROOT = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------------------------- locations


def shared_root() -> Path:
    """The shared data folder: ``$HSGON_SHARED``, else ``../shared`` beside the repository."""
    env = os.environ.get(ENV_SHARED)
    return Path(env) if env else REPO_ROOT.parent / "shared"


def models_dir() -> Path | None:
    env = os.environ.get(ENV_MODELS_DIR)
    return Path(env).expanduser() if env else None


def user_models_dir() -> Path:
    """The user's model folder: ``$HSGON_MODELS_DIR``, else ``~/.cache/hsgon/models`` (may not exist yet)."""
    return models_dir() or DEFAULT_USER_MODELS_DIR.expanduser()


def package_dir(module: str) -> Path | None:
    """Where a top-level package is installed, without importing it (None when absent)."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    if spec.origin and spec.origin not in ("built-in", "frozen"):
        return Path(spec.origin).parent
    return None


_HASH_CACHE: dict[tuple[str, int, int], str] = {}


def sha256_file(path: str | Path) -> str:
    """The sha256 of a file, memoised on (path, size, mtime) within the process."""
    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    cached = _HASH_CACHE.get(key)
    if cached is not None:
        return cached
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    _HASH_CACHE[key] = result = digest.hexdigest()
    return result



@dataclass(frozen=True)
class Location:
    """Where a model file was found, and how."""

    path: Path
    via: str  # explicit | HSGON_MODELS_DIR | pypi <package> | shared



@dataclass(frozen=True)
class VerifyResult:
    name: str
    role: str
    status: str  # ok | mismatch | unknown (present, nothing to check against) | missing
    path: Path | None
    via: str | None
    expected_sha256: str | None
    actual_sha256: str | None
    expected_size: int | None
    actual_size: int | None
    message: str

    @property
    def present(self) -> bool:
        return self.status != "missing"

    @property
    def ok(self) -> bool:
        """Present and not known to be wrong."""
        return self.status in ("ok", "unknown")

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "role": self.role,
            "status": self.status,
            "path": str(self.path) if self.path else None,
            "via": self.via,
            "expected_sha256": self.expected_sha256,
            "actual_sha256": self.actual_sha256,
            "expected_size": self.expected_size,
            "actual_size": self.actual_size,
            "message": self.message,
        }
