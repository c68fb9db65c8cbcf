"""Shared fixtures. Real data lives beside the project (../shared) or where an env var says.

Tests that need real data skip with a reason when it is absent, except under CI (CI=true),
where missing data is a failure: CI must never pass by skipping the real-data tests.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NoReturn

import pytest

ROOT = Path(__file__).resolve().parents[1]

from PIL import Image  # noqa: E402 - kept before any test imports ultralytics

_PILLOW_OPEN = Image.open


@pytest.fixture(autouse=True)
def _pillow_unpatched():
    """Ultralytics replaces ``PIL.Image.open`` process-wide when imported (an open that needs pi_heif);
    every other test must see Pillow's own, as a user's process without Ultralytics does."""
    yield
    Image.open = _PILLOW_OPEN
SHARED = Path(os.environ.get("HSGON_SHARED", ROOT.parent / "shared"))


def skip_or_fail(message: str) -> NoReturn:
    """Real data or a real model is missing: skip with the reason, but fail under CI (CI=true)."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message + " -- required under CI")
    pytest.skip(message)


def require_path(env_var: str, default: Path, what: str) -> Path:
    path = Path(os.environ.get(env_var) or default)
    if not path.exists():
        skip_or_fail(f"{what} not found at {path} (set {env_var})")
    return path


@pytest.fixture(scope="session")
def ithor_path() -> Path:
    """The real iTHOR scene file: shipped as package data, so it is always there ($HSGON_ITHOR_SCENES overrides)."""
    from hsgon_local.world.scenes import builtin_scene_files

    return require_path("HSGON_ITHOR_SCENES", builtin_scene_files()[0], "iTHOR scene file")


@pytest.fixture(scope="session")
def ithor_scenes(ithor_path: Path):
    from hsgon_local.world.scenes import load_scenes

    return load_scenes(ithor_path)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return require_path("HSGON_SHARED", SHARED, "shared data folder")


@pytest.fixture(scope="module")
def thor() -> None:
    """The real ai2thor package (its Controller and the WsgiServer our fake Unity peer talks to)."""
    try:
        import ai2thor.controller  # noqa: F401
        import ai2thor.wsgi_server  # noqa: F401
    except ImportError as exc:
        skip_or_fail(f"ai2thor is not installed ({exc}): pip install 'hsgon-local[ai2thor]'")


@pytest.fixture(scope="session")
def minilm_encoder():
    """The real MiniLM text encoder (its ONNX file and tokenizer from the installed model package or $HSGON_SHARED)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    try:
        return MiniLMTextEncoder()
    except Exception as exc:  # noqa: BLE001 - any missing model file: skip (fail under CI)
        skip_or_fail(f"MiniLM text encoder not available: {exc}")
