"""What ``hsgon --version`` prints: hsgon's version, Python's, and the key packages' (or that they are missing).

Read from the installed distributions' metadata, so nothing heavy (torch, llama.cpp) is imported.
"""

from __future__ import annotations

import platform
import sys
from importlib.metadata import PackageNotFoundError, version

# The packages whose version decides what a run does or whether it starts, in the order printed.
KEY_PACKAGES = ("numpy", "pillow", "onnxruntime", "tokenizers", "llama-cpp-python", "torch", "torchvision",
                "transformers", "openai", "ai2thor")
MISSING = "not installed"


def installed_version(distribution: str) -> str | None:
    try:
        return version(distribution)
    except PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """hsgon-local, Python and each key package, in order; None for a package that is not installed."""
    from hsgon_local.bench.provenance import package_version

    python = f"{platform.python_version()} ({platform.python_implementation()}, {sys.platform} {platform.machine()})"
    return {"hsgon-local": package_version(), "python": python} | {p: installed_version(p) for p in KEY_PACKAGES}


def version_report() -> str:
    rows = versions()
    width = max(map(len, rows))
    return "\n".join(f"{name:<{width}}  {MISSING if value is None else value}" for name, value in rows.items())
