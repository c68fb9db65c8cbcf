"""Hugging Face transformers models as perception adapters: the LangSAM segmenter and the BLIP encoders.

- ``LangSamSegmenter`` (``Segmenter``, ``name = "langsam"``): the LangSAM idea on transformers' own models.
  GroundingDINO (``GroundingDinoForObjectDetection``) turns the requested names into boxes; SAM (``SamModel``)
  or SAM2 (``Sam2Model``), whichever the folder holds, turns every box into a mask in one forward pass.
  Each query's score for a name is the highest sigmoid of its token logits over that name's own tokens in
  the prompt (``"countertop. dining table."``), so a box is always labelled with a name that was asked
  for, never with a phrase GroundingDINO stitched from neighbouring tokens. Boxes below ``box_threshold``
  are dropped, same-name boxes overlapping more than ``nms_iou`` are suppressed (GroundingDINO's queries
  often repeat one object), and at most ``max_instances`` boxes (best first) go to SAM. A mask is kept only
  inside its own box: a box-prompted mask that leaks out of its box is a SAM failure, and its pixels would
  pull another surface's depth into the workspace. A box whose mask is empty keeps the box as its mask
  (counted as ``box_fallbacks`` in ``pop_usage``). A SAM/SAM2 folder without processor files (the hub's
  ``facebook/sam2-hiera-tiny-hf`` has only config.json and weights) gets the model's default processor.
- ``BlipTextEncoder`` (``TextEncoder``, ``name = "blip"``) and ``BlipImageEncoder`` (``ImageEncoder``,
  ``name = "blip-image"``): the image-text retrieval towers of ``BlipForImageTextRetrieval`` (the [CLS]
  state through ``text_proj`` / ``vision_proj``, as BLIP's retrieval does) or ``BlipModel``'s
  ``get_text_features`` / ``get_image_features``; rows are L2-normalised. An image embedding is the crop
  of a box plus 10 % context on each side.

Every model loads from a local transformers folder (``save_pretrained`` layout: ``config.json``, weights,
processor files); nothing is downloaded (``local_files_only``). torch and transformers are imported only when
an adapter is built (extra ``transformers``). What this refuses, as ``UserError``s naming the thing: a folder
that is not a loadable model of the expected kind, a frame that is not (H, W, 3) uint8, a box with no pixels
inside the frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from hsgon_local.types import Box2D, Observation, Segment
from hsgon_local.types.errors import UserError, import_extra

EXTRA = "transformers"
CROP_CONTEXT = 0.1  # share of the box's size added on each side of an image crop: a little surrounding helps
TEXT_MAX_TOKENS = 64  # object and workspace names are a few words; BLIP was trained on captions of <= 35 tokens
BATCH = 16  # crops or texts per forward pass: bounds memory on a robot
PROCESSOR_FILES = ("processor_config.json", "preprocessor_config.json")


class TransformersModelError(UserError, ValueError):
    """A model folder that can't be used: missing, not a transformers model folder, or another kind of model."""


class FrameError(UserError, ValueError):
    """A frame an adapter cannot read: not an (H, W, 3) uint8 RGB image."""


class BoxError(UserError, ValueError):
    """A box an image encoder cannot crop: not four finite numbers, or no pixels inside the frame."""


# ---------------------------------------------------------------- loading


def import_torch_transformers(what: str) -> tuple[Any, Any]:
    """torch and transformers, or the one-line error naming the extra that brings them."""
    return import_extra("torch", EXTRA, what), import_extra("transformers", EXTRA, what)


def model_type_of(folder: Path, what: str) -> str:
    """The ``model_type`` a transformers folder declares in its config.json (checked before any weights load)."""
    import json

    config = folder / "config.json"
    if not folder.is_dir():
        raise TransformersModelError(f"{what}: model folder {folder} does not exist")
    try:
        data = json.loads(config.read_text())
    except FileNotFoundError:
        raise TransformersModelError(f"{what}: {folder} has no config.json: not a transformers model folder "
                                     "(save it with save_pretrained)") from None
    except (OSError, ValueError) as exc:
        raise TransformersModelError(f"{what}: {config} is not readable JSON ({exc})") from None
    kind = data.get("model_type") if isinstance(data, dict) else None
    if not isinstance(kind, str):
        raise TransformersModelError(f"{what}: {config} names no model_type")
    return kind


def load_pretrained(loader: Callable[..., Any], folder: Path, what: str) -> Any:
    """``loader.from_pretrained(folder)`` offline, its failures turned into one line naming the folder."""
    try:
        return loader.from_pretrained(str(folder), local_files_only=True)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TransformersModelError(f"{what}: {folder} could not be loaded ({detail[:300]})") from None


def set_threads(torch: Any, threads: int) -> None:
    if not 1 <= threads <= 256:
        raise ValueError(f"threads must be 1..256, got {threads}")
    torch.set_num_threads(threads)  # process-wide: torch has no per-model thread count


# ---------------------------------------------------------------- frames, boxes and crops


def frame_image(observation: Observation, who: str) -> Image.Image:
    rgb = observation.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        raise FrameError(f"{who}: the frame must be an (H, W, 3) uint8 RGB image, got {shape} "
                         f"{getattr(rgb, 'dtype', type(rgb).__name__)}")
    if rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise FrameError(f"{who}: the frame is {rgb.shape[1]}x{rgb.shape[0]} pixels: too small to see anything")
    return Image.fromarray(np.ascontiguousarray(rgb))


def clip_box(box: Sequence[float], width: int, height: int) -> Box2D | None:
    """A float box as integer pixels ``(x1, y1, x2, y2)``, x2/y2 exclusive, inside the frame; None if empty."""
    x1, y1 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
    x2, y2 = min(width, math.ceil(box[2])), min(height, math.ceil(box[3]))
    return (x1, y1, x2, y2) if x2 > x1 and y2 > y1 else None


def crop_boxes(image: Image.Image, boxes: Sequence[Sequence[float]], who: str,
               context: float = CROP_CONTEXT) -> list[Image.Image]:
    """One crop per box, widened by ``context`` of its size on each side and clipped to the frame."""
    crops = []
    for index, box in enumerate(boxes):
        values = [float(v) for v in box] if len(box) == 4 else []
        if len(values) != 4 or not all(math.isfinite(v) for v in values):
            raise BoxError(f"{who}: box {index} must be four finite numbers (x1, y1, x2, y2), got {tuple(box)!r}")
        pad_x, pad_y = (values[2] - values[0]) * context, (values[3] - values[1]) * context
        widened = (values[0] - pad_x, values[1] - pad_y, values[2] + pad_x, values[3] + pad_y)
        clipped = clip_box(widened, image.width, image.height) if values[2] > values[0] and values[3] > values[1] else None
        if clipped is None:
            raise BoxError(f"{who}: box {index} {tuple(box)!r} has no pixels inside the {image.width}x{image.height} frame")
        crops.append(image.crop(clipped))
    return crops


def l2_normalise(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows, dtype=np.float32)
    norms = np.linalg.norm(rows, axis=1, keepdims=True)
    return rows / np.maximum(norms, 1e-12)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    inter_w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    inter_h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = inter_w * inter_h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def suppress_overlaps(found: Sequence[tuple[str, float, Box2D]], iou: float) -> list[tuple[str, float, Box2D]]:
    """Greedy same-name NMS, best score first (ties keep the earlier query: deterministic)."""
    kept: list[tuple[str, float, Box2D]] = []
    for item in sorted(found, key=lambda f: -f[1]):
        if all(k[0] != item[0] or box_iou(k[2], item[2]) <= iou for k in kept):
            kept.append(item)
    return kept


# ---------------------------------------------------------------- LangSAM: GroundingDINO boxes -> SAM / SAM2 masks


def grounding_prompt(names: Sequence[str]) -> tuple[str, list[tuple[int, int]]]:
    """GroundingDINO's prompt (lower case, each name ended by '.') and each name's character span in it."""
    parts, spans, cursor = [], [], 0
    for name in names:
        spans.append((cursor, cursor + len(name)))
        parts.append(f"{name}.")
        cursor += len(name) + 2  # the '.' and the space after it
    return " ".join(parts), spans


def clean_names(names: Sequence[str]) -> list[str]:
    """Requested names as GroundingDINO reads them: stripped, lower case, no '.', each once, in order."""
    cleaned: list[str] = []
    for name in names:
        text = " ".join(str(name).replace(".", " ").lower().split())
        if text and text not in cleaned:
            cleaned.append(text)
    return cleaned


def default_sam_processor(transformers: Any, kind: str, config: Any) -> Any:
    """SAM's or SAM2's default processor (ImageNet normalisation) sized to the model's own input."""
    if kind == "sam":
        side = int(config.vision_config.image_size)
        images = transformers.SamImageProcessor(size={"longest_edge": side}, pad_size={"height": side, "width": side})
        return transformers.SamProcessor(image_processor=images)
    height, width = (int(v) for v in config.vision_config.backbone_config.image_size)
    return transformers.Sam2Processor(image_processor=transformers.Sam2ImageProcessor(size={"height": height,
                                                                                             "width": width}))


class LangSamSegmenter:
    """Segmenter: names -> GroundingDINO boxes -> SAM/SAM2 masks, one ``Segment`` per instance (best first)."""

    name = "langsam"

    def __init__(self, grounding_dir: str | Path, sam_dir: str | Path, box_threshold: float = 0.3,
                 nms_iou: float = 0.5, max_instances: int = 16, threads: int = 1) -> None:
        if not 0.0 <= box_threshold <= 1.0 or not 0.0 <= nms_iou <= 1.0:
            raise ValueError(f"box_threshold and nms_iou must be in [0, 1], got {box_threshold}, {nms_iou}")
        if max_instances < 1:
            raise ValueError(f"max_instances must be >= 1, got {max_instances}")
        self.box_threshold, self.nms_iou, self.max_instances = box_threshold, nms_iou, max_instances
        torch, transformers = import_torch_transformers("the LangSAM segmenter")
        set_threads(torch, threads)
        self._torch = torch
        self._load_grounding(transformers, Path(grounding_dir))
        self._load_sam(transformers, Path(sam_dir))
        self._usage = {"boxes": 0.0, "box_fallbacks": 0.0}

    def _load_grounding(self, transformers: Any, folder: Path) -> None:
        what = "the LangSAM grounding model (GroundingDINO)"
        kind = model_type_of(folder, what)
        if kind != "grounding-dino":
            raise TransformersModelError(f"{what}: {folder} holds a {kind!r} model, not grounding-dino")
        self._grounding = load_pretrained(transformers.GroundingDinoForObjectDetection, folder, what).eval()
        processor = load_pretrained(transformers.AutoProcessor, folder, what)
        self._grounding_images, self._tokenizer = processor.image_processor, processor.tokenizer
        self._max_text_len = int(self._grounding.config.max_text_len)

    def _load_sam(self, transformers: Any, folder: Path) -> None:
        what = "the LangSAM mask model (SAM or SAM2)"
        kind = model_type_of(folder, what)
        models = {"sam": transformers.SamModel, "sam2": transformers.Sam2Model}
        if kind not in models:
            raise TransformersModelError(f"{what}: {folder} holds a {kind!r} model, not sam or sam2")
        self.sam_kind = kind
        self._sam = load_pretrained(models[kind], folder, what).eval()
        if any((folder / name).is_file() for name in PROCESSOR_FILES):
            self._sam_processor = load_pretrained(transformers.AutoProcessor, folder, what)
        else:  # facebook/sam2-hiera-tiny-hf ships no processor file: build the default one at the model's input size
            self._sam_processor = default_sam_processor(transformers, kind, self._sam.config)

    def pop_usage(self) -> dict[str, float]:
        usage, self._usage = self._usage, {"boxes": 0.0, "box_fallbacks": 0.0}
        return usage

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]:
        image = frame_image(observation, "langsam")
        found = self.ground_image(image, names)
        masks = self.masks_for_boxes(image, [box for _, _, box in found])
        return [Segment(name, box, mask, score) for (name, score, box), mask in zip(found, masks, strict=True)]

    # -- GroundingDINO

    def ground(self, observation: Observation, names: Sequence[str]) -> list[tuple[str, float, Box2D]]:
        """The boxes GroundingDINO finds for the names: (name, score, box in frame pixels), best first."""
        return self.ground_image(frame_image(observation, "langsam"), names)

    def ground_image(self, image: Image.Image, names: Sequence[str]) -> list[tuple[str, float, Box2D]]:
        wanted = clean_names(names)
        if not wanted:
            return []
        pixels = self._grounding_images(images=image, return_tensors="pt")
        found: list[tuple[str, float, Box2D]] = []
        for chunk in self._prompt_chunks(wanted):
            found += self._ground_chunk(image, pixels, chunk)
        kept = suppress_overlaps(found, self.nms_iou)[: self.max_instances]
        self._usage["boxes"] += len(kept)
        return kept

    def _prompt_chunks(self, names: list[str]) -> list[list[str]]:
        """Names split so each prompt fits the model's text length (its tokens past it would be cut off)."""
        chunks: list[list[str]] = [[]]
        for name in names:
            trial = chunks[-1] + [name]
            if chunks[-1] and len(self._tokenizer(grounding_prompt(trial)[0])["input_ids"]) > self._max_text_len:
                chunks.append([name])
            else:
                chunks[-1] = trial
        return chunks

    def _ground_chunk(self, image: Image.Image, pixels: Any, names: list[str]) -> list[tuple[str, float, Box2D]]:
        torch = self._torch
        prompt, spans = grounding_prompt(names)
        text = self._tokenizer(prompt, return_tensors="pt", return_offsets_mapping=True, truncation=True,
                               max_length=self._max_text_len)
        offsets = text.pop("offset_mapping")[0].tolist()
        with torch.inference_mode():
            out = self._grounding(pixel_values=pixels["pixel_values"], pixel_mask=pixels.get("pixel_mask"), **text)
        token_scores = out.logits[0].sigmoid().float().numpy()  # (queries, max_text_len)
        per_name = np.stack([self._name_scores(token_scores, offsets, span) for span in spans], axis=1)
        best = per_name.argmax(axis=1)
        scores = per_name[np.arange(len(best)), best]
        found = []
        for query in np.flatnonzero(scores >= self.box_threshold):
            box = self._frame_box(out.pred_boxes[0, query].float().numpy(), image.width, image.height)
            if box is not None:
                found.append((names[int(best[query])], float(scores[query]), box))
        return found

    @staticmethod
    def _name_scores(token_scores: np.ndarray, offsets: list[list[int]], span: tuple[int, int]) -> np.ndarray:
        tokens = [i for i, (start, end) in enumerate(offsets) if end > start and start >= span[0] and end <= span[1]]
        tokens = [i for i in tokens if i < token_scores.shape[1]]
        return token_scores[:, tokens].max(axis=1) if tokens else np.zeros(token_scores.shape[0], np.float32)

    @staticmethod
    def _frame_box(cxcywh: np.ndarray, width: int, height: int) -> Box2D | None:
        # GroundingDINO's boxes are centre/size relative to the image it was given (one image: no batch padding)
        cx, cy, w, h = (float(v) for v in cxcywh)
        return clip_box(((cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height),
                        width, height)

    # -- SAM / SAM2

    def masks_for_boxes(self, image: Image.Image, boxes: Sequence[Box2D]) -> list[np.ndarray]:
        """One (H, W) bool mask per box, in frame pixels, kept inside its box (the box itself when SAM finds nothing)."""
        if not boxes:
            return []
        torch = self._torch
        inputs = self._sam_processor(images=image, input_boxes=[[[float(v) for v in box] for box in boxes]],
                                     return_tensors="pt")
        with torch.inference_mode():
            out = self._sam(pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=False)
        if self.sam_kind == "sam":
            masks = self._sam_processor.post_process_masks(out.pred_masks, inputs["original_sizes"],
                                                           inputs["reshaped_input_sizes"])
        else:
            masks = self._sam_processor.post_process_masks(out.pred_masks, inputs["original_sizes"])
        frame_masks = masks[0][:, 0].numpy().astype(bool)  # (boxes, H, W)
        return [self._inside_box(mask, box) for mask, box in zip(frame_masks, boxes, strict=True)]

    def _inside_box(self, mask: np.ndarray, box: Box2D) -> np.ndarray:
        x1, y1, x2, y2 = box
        kept = np.zeros_like(mask)
        kept[y1:y2, x1:x2] = mask[y1:y2, x1:x2]
        if not kept.any():
            kept[y1:y2, x1:x2] = True
            self._usage["box_fallbacks"] += 1
        return kept


# ---------------------------------------------------------------- BLIP encoders


class _Blip:
    """A BLIP model folder loaded once: the retrieval model (``blip``) or the contrastive ``BlipModel``."""

    def __init__(self, folder: str | Path, threads: int, what: str) -> None:
        torch, transformers = import_torch_transformers(what)
        set_threads(torch, threads)
        folder = Path(folder)
        kind = model_type_of(folder, what)
        if kind != "blip":
            raise TransformersModelError(f"{what}: {folder} holds a {kind!r} model, not blip")
        architectures = load_pretrained(transformers.AutoConfig, folder, what).architectures or []
        self.retrieval = "BlipModel" not in architectures  # the registry's blip-itm-base-coco is a retrieval model
        loader = transformers.BlipForImageTextRetrieval if self.retrieval else transformers.BlipModel
        self.torch, self.model = torch, load_pretrained(loader, folder, what).eval()
        self.processor = load_pretrained(transformers.AutoProcessor, folder, what)
        config = self.model.config
        self.dim = int(config.image_text_hidden_size if self.retrieval else config.projection_dim)

    def text_features(self, texts: list[str]) -> np.ndarray:
        tokens = self.processor.tokenizer(texts, padding=True, truncation=True, max_length=TEXT_MAX_TOKENS,
                                          return_tensors="pt")
        with self.torch.inference_mode():
            if self.retrieval:
                states = self.model.text_encoder(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"])
                features = self.model.text_proj(states.last_hidden_state[:, 0, :])
            else:
                features = _pooled(self.model.get_text_features(input_ids=tokens["input_ids"],
                                                                attention_mask=tokens["attention_mask"]))
        return features.float().numpy()

    def image_features(self, crops: list[Image.Image]) -> np.ndarray:
        pixels = self.processor.image_processor(images=crops, return_tensors="pt")["pixel_values"]
        with self.torch.inference_mode():
            if self.retrieval:
                states = self.model.vision_model(pixel_values=pixels)
                features = self.model.vision_proj(states.last_hidden_state[:, 0, :])
            else:
                features = _pooled(self.model.get_image_features(pixel_values=pixels))
        return features.float().numpy()


def _pooled(output: Any) -> Any:
    # transformers 5 returns an output object from get_*_features; 4.x returned the tensor itself
    return getattr(output, "pooler_output", output)


def encode_in_batches(items: Sequence[Any], dim: int, run: Callable[[list[Any]], np.ndarray]) -> np.ndarray:
    if not items:
        return np.zeros((0, dim), dtype=np.float32)
    rows = [run(list(items[start:start + BATCH])) for start in range(0, len(items), BATCH)]
    return l2_normalise(np.concatenate(rows, axis=0))


class TextCache:
    """Embeddings by exact text (rankers ask for the same names at every decision); bounded, oldest out first."""

    def __init__(self, size: int = 4096) -> None:
        self.size, self._rows = size, {}  # type: dict[str, np.ndarray]

    def encode(self, texts: Sequence[str], dim: int, run: Callable[[list[str]], np.ndarray]) -> np.ndarray:
        texts = [str(t) for t in texts]
        missing = list(dict.fromkeys(t for t in texts if t not in self._rows))
        if missing:
            for text, row in zip(missing, encode_in_batches(missing, dim, run), strict=True):
                if len(self._rows) >= self.size:
                    self._rows.pop(next(iter(self._rows)))
                self._rows[text] = row
        if not texts:
            return np.zeros((0, dim), dtype=np.float32)
        return np.stack([self._rows[t] for t in texts]).astype(np.float32)


class BlipTextEncoder:
    """TextEncoder: BLIP's retrieval text tower; ``encode(texts)`` -> float32 [n, dim], L2-normalised rows."""

    name = "blip"

    def __init__(self, folder: str | Path, threads: int = 1) -> None:
        self._blip = _Blip(folder, threads, "the BLIP text encoder")
        self.dim = self._blip.dim
        self._cache = TextCache()

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        return self._cache.encode(texts, self.dim, self._blip.text_features)


class BlipImageEncoder:
    """ImageEncoder: BLIP's retrieval image tower on box crops; float32 [boxes, dim], L2-normalised rows."""

    name = "blip-image"

    def __init__(self, folder: str | Path, threads: int = 1) -> None:
        self._blip = _Blip(folder, threads, "the BLIP image encoder")
        self.dim = self._blip.dim

    def encode_images(self, observation: Observation, boxes: Sequence[Sequence[float]]) -> np.ndarray:
        crops = crop_boxes(frame_image(observation, self.name), boxes, self.name)
        return encode_in_batches(crops, self.dim, self._blip.image_features)
