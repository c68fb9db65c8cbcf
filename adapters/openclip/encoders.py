"""OpenCLIP text and image encoders from local files: ``OpenClipTextEncoder`` (``TextEncoder``, ``name = "openclip"``)
and ``OpenClipImageEncoder`` (``ImageEncoder``, ``name = "openclip-image"``).

A model is either a folder in the Hugging Face layout OpenCLIP publishes (``open_clip_config.json`` with
``model_cfg`` and ``preprocess_cfg``, beside ``open_clip_pytorch_model.bin`` or ``open_clip_model.safetensors``),
loaded with OpenCLIP's own ``local-dir:`` schema, or a bare checkpoint file plus its architecture name
(``ViT-B-32``), loaded with ``create_model_and_transforms(architecture, pretrained=file)``. Texts go through
the model's tokenizer (the BPE vocabulary ships inside the open_clip package, so nothing is downloaded); an
image embedding is the crop of a box plus 10 % context on each side, through the model's own evaluation
transform. Rows are L2-normalised.

What this refuses, as ``UserError``s naming the file: a folder without ``open_clip_config.json`` or without
weights (OpenCLIP itself would only warn and go on with random weights), a bare checkpoint without an
architecture, an unknown architecture, a checkpoint that does not fit its architecture. torch and open_clip
are imported only when an encoder is built (extra ``openclip``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from hsgon_local.adapters.transformers.models import TextCache, crop_boxes, encode_in_batches, frame_image, set_threads
from PIL import Image

from hsgon_local.types import Observation
from hsgon_local.types.errors import UserError, import_extra

EXTRA = "openclip"
CONFIG_FILE = "open_clip_config.json"
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pth", ".pt")


class OpenClipModelError(UserError, ValueError):
    """OpenCLIP files that can't be used; the message names the file and the fix."""


def import_open_clip(what: str) -> tuple[Any, Any]:
    return import_extra("torch", EXTRA, what), import_extra("open_clip", EXTRA, what, package="open_clip_torch")


def model_identifier(path: Path, architecture: str | None, what: str) -> tuple[str, str | None]:
    """(model name for open_clip, checkpoint for ``pretrained``) after checking the files are there."""
    if path.is_dir():
        if not (path / CONFIG_FILE).is_file():
            raise OpenClipModelError(f"{what}: {path} has no {CONFIG_FILE}: not an OpenCLIP model folder (give the "
                                     "folder OpenCLIP's hub repo holds, or a checkpoint file with --clip-architecture)")
        if not any(p.suffix in WEIGHT_SUFFIXES and p.is_file() for p in path.iterdir()):
            raise OpenClipModelError(f"{what}: {path} holds no weights (open_clip_pytorch_model.bin or "
                                     "open_clip_model.safetensors)")
        return f"local-dir:{path}", None
    if not path.is_file():
        raise OpenClipModelError(f"{what}: {path} does not exist")
    if not architecture:
        raise OpenClipModelError(f"{what}: {path} is a bare checkpoint: name its architecture with "
                                 "--clip-architecture (e.g. ViT-B-32)")
    return architecture, str(path)


class _OpenClip:
    """One OpenCLIP model, its evaluation transform and its tokenizer, loaded once."""

    def __init__(self, path: str | Path, architecture: str | None, threads: int, what: str) -> None:
        torch, open_clip = import_open_clip(what)
        set_threads(torch, threads)
        path = Path(path)
        name, checkpoint = model_identifier(path, architecture, what)
        if checkpoint is not None and name not in open_clip.list_models():
            raise OpenClipModelError(f"{what}: unknown OpenCLIP architecture {name!r} (open_clip.list_models() "
                                     "names them, e.g. ViT-B-32)")
        try:
            model, _, self.preprocess = open_clip.create_model_and_transforms(name, pretrained=checkpoint,
                                                                              load_weights=True)
            self.tokenizer = open_clip.get_tokenizer(name if checkpoint is None else architecture)
        except (OSError, ValueError, KeyError, RuntimeError, AssertionError) as exc:  # open_clip asserts on shapes
            detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise OpenClipModelError(f"{what}: {path} could not be loaded ({detail[:300]})") from None
        self.torch, self.model = torch, model.eval()
        self.dim = int(self.model.text_projection.shape[1]) if _has_matrix(self.model, "text_projection") \
            else int(self.encode_texts(["x"]).shape[1])

    def encode_texts(self, texts: list[str]) -> np.ndarray:
        with self.torch.inference_mode():
            return self.model.encode_text(self.tokenizer(texts)).float().numpy()

    def encode_crops(self, crops: list[Image.Image]) -> np.ndarray:
        pixels = self.torch.stack([self.preprocess(crop) for crop in crops])
        with self.torch.inference_mode():
            return self.model.encode_image(pixels).float().numpy()


def _has_matrix(model: Any, attribute: str) -> bool:
    value = getattr(model, attribute, None)
    return value is not None and getattr(value, "ndim", 0) == 2


class OpenClipTextEncoder:
    """TextEncoder: OpenCLIP's text tower; ``encode(texts)`` -> float32 [n, dim], L2-normalised rows."""

    name = "openclip"

    def __init__(self, path: str | Path, architecture: str | None = None, threads: int = 1) -> None:
        self._clip = _OpenClip(path, architecture, threads, "the OpenCLIP text encoder")
        self.dim = self._clip.dim
        self._cache = TextCache()

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        return self._cache.encode(texts, self.dim, self._clip.encode_texts)


class OpenClipImageEncoder:
    """ImageEncoder: OpenCLIP's image tower on box crops; float32 [boxes, dim], L2-normalised rows."""

    name = "openclip-image"

    def __init__(self, path: str | Path, architecture: str | None = None, threads: int = 1) -> None:
        self._clip = _OpenClip(path, architecture, threads, "the OpenCLIP image encoder")
        self.dim = self._clip.dim

    def encode_images(self, observation: Observation, boxes: Sequence[Sequence[float]]) -> np.ndarray:
        crops = crop_boxes(frame_image(observation, self.name), boxes, self.name)
        return encode_in_batches(crops, self.dim, self._clip.encode_crops)
