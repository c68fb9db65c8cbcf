"""Every adapter's config, registered by name, and the profile / preset tables built from them.

One frozen dataclass per adapter: its fields are what a user may set (the ``flag`` metadata makes the
command-line option), ``build()`` imports the adapter and its heavy packages only when called, and
model names go through ``hsgon_local.models.files.resolve_model`` (the registry) and nowhere else.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hsgon_local.config.run_config import AdapterConfig, BuildContext, ConfigError, RunConfig, flag, register_adapter
from hsgon_local.models.files import resolve_model

DEFAULT_LOCAL_LLM = "smollm2-135m-instruct-q4_1"
DEFAULT_OPENAI_MODEL = "gpt-4o"
LVLM_MODES = ("per_object", "batched")


def _fraction(value: float, where: str) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{where} must be in [0, 1], got {value}")


def _threads(value: int, where: str) -> None:
    if not 1 <= value <= 256:
        raise ConfigError(f"{where} must be 1..256, got {value}")


# ---------------------------------------------------------------- oracle perception (simulator truth)


@register_adapter("oracle-detector", "detector")
@dataclass(frozen=True)
class OracleDetectorConfig(AdapterConfig):
    miss_rate: float = 0.0  # seeded noise: share of instances not detected
    min_pixels: int = 30
    jitter: int = 0  # seeded noise: box corners moved by up to this many pixels (and no mask)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle import OracleDetector

        _fraction(self.miss_rate, "detector.miss_rate")
        if not 0 <= self.jitter <= 1000:
            raise ConfigError(f"detector.jitter must be 0..1000 pixels, got {self.jitter}")
        return OracleDetector(min_pixels=self.min_pixels, miss_rate=self.miss_rate, seed=context.seed,
                              jitter=self.jitter)


@register_adapter("oracle-lvlm", "lvlm")
@dataclass(frozen=True)
class OracleLVLMConfig(AdapterConfig):
    wrong_rate: float = 0.0  # seeded noise: share of workspace names replaced by a wrong one

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle import OracleWorkspaceLVLM

        _fraction(self.wrong_rate, "lvlm.wrong_rate")
        return OracleWorkspaceLVLM(wrong_rate=self.wrong_rate, seed=context.seed)


@register_adapter("oracle-segmenter", "segmenter")
@dataclass(frozen=True)
class OracleSegmenterConfig(AdapterConfig):
    min_pixels: int = 30

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle import OracleSegmenter

        return OracleSegmenter(min_pixels=self.min_pixels)


# ---------------------------------------------------------------- text encoders


@register_adapter("minilm", "text_encoder")
@dataclass(frozen=True)
class MiniLMConfig(AdapterConfig):
    threads: int = 1

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": ("minilm-l6-v2-int8", "text_encoder"), "tokenizer": ("minilm-l6-v2-tokenizer", "tokenizer")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.minilm import MiniLMTextEncoder

        _threads(self.threads, "text_encoder.threads")
        return MiniLMTextEncoder(threads=self.threads)


# ---------------------------------------------------------------- rankers without a model


@register_adapter("semantic", "ranker")
@dataclass(frozen=True)
class SemanticConfig(AdapterConfig):
    workspace_weight: float = 1.0
    object_weight: float = 1.0
    # 1.0 weighs the room level as the other two (fixed a priori, not tuned on any episode set): selection.py
    room_weight: float = field(default=1.0, metadata=flag(
        "--room-weight", "weight of the room term in the semantic score (default 1.0; 0 = no room layer in the score)"))

    def build(self, context: BuildContext) -> Any:
        import math

        from hsgon_local.ranking.rankers import SemanticRanker

        if not math.isfinite(self.room_weight) or self.room_weight < 0:
            raise ConfigError(f"--room-weight (ranker.room_weight) must be a number >= 0 (0 turns the room term off), "
                              f"got {self.room_weight}")
        return SemanticRanker(context.text_encoder, self.workspace_weight, self.object_weight, self.room_weight)


@register_adapter("nonhier", "ranker")
@dataclass(frozen=True)
class NonHierarchicalConfig(AdapterConfig):
    radius: float = 0.7  # the paper's ablation: objects within this many metres of object j

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import NonHierarchicalRanker

        return NonHierarchicalRanker(context.text_encoder, self.radius)


@register_adapter("random", "ranker")
@dataclass(frozen=True)
class RandomConfig(AdapterConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import RandomRanker

        return RandomRanker(context.seed)


@register_adapter("nearest", "ranker")
@dataclass(frozen=True)
class NearestConfig(AdapterConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import NearestRanker

        return NearestRanker()


@register_adapter("oracle", "ranker")
@dataclass(frozen=True)
class OracleRankerConfig(AdapterConfig):
    """The upper bound (true distance to the target): it reads the evaluator's ground truth, so ``build()`` gives
    only an empty slot that ``hsgon_local.evaluation.runs.run_configured_episode`` fills for each episode it runs; ranking
    with it anywhere else raises ``OracleOutsideRunnerError``."""

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.evaluation.runs import OracleSlot

        return OracleSlot()


@register_adapter("vlfm", "ranker")
@dataclass(frozen=True)
class VLFMConfig(AdapterConfig):
    """The VLFM-style baseline: frontiers of the observed grid, valued by a semantic value map (docs/protocol.md)."""

    view_half_angle: float = 45.0  # degrees either side of the direction to an object that its value is painted on

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.frontier import FrontierRanker

        if not 0.0 < self.view_half_angle <= 180.0:
            raise ConfigError(f"ranker.view_half_angle must be in (0, 180] degrees, got {self.view_half_angle}")
        return FrontierRanker(context.text_encoder, self.view_half_angle)


# ---------------------------------------------------------------- llama.cpp (local models)

_LLM_MODEL = flag("--llm-model", f"GGUF path or registry name for the local LLM rankers (default {DEFAULT_LOCAL_LLM})",
                  metavar="GGUF")
_THREADS = flag("--llm-threads", "CPU threads for llama.cpp models (default 2)")


@dataclass(frozen=True)
class _LlamaCppRankerConfig(AdapterConfig):
    model: str = field(default=DEFAULT_LOCAL_LLM, metadata=_LLM_MODEL)
    threads: int = field(default=2, metadata=_THREADS)
    # "longest": a decision reuses the KV cache of the episode's previous prompt (the graph grows at its end),
    # which cut decisions from ~3-5 s to ~1-1.8 s here; the agent resets the ranker, and so the cache, at every
    # episode start, so an answer depends only on its own episode.
    prefix_cache: str = "longest"
    is_model = True

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "llm")}

    def llama_config(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppConfig

        _threads(self.threads, "--llm-threads")
        path = resolve_model(self.model, "llm", "--llm-model", "gguf")
        return LlamaCppConfig(model_path=str(path), n_threads=self.threads, seed=context.seed,
                              prefix_cache=self.prefix_cache)


@register_adapter("llamacpp-llm", "ranker")
@dataclass(frozen=True)
class LlamaCppLLMConfig(_LlamaCppRankerConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppRanker

        return LlamaCppRanker(self.llama_config(context))


@register_adapter("llamacpp-cooccurrence", "ranker")
@dataclass(frozen=True)
class LlamaCppCooccurrenceConfig(_LlamaCppRankerConfig):
    """How likely the model finds the target among each workspace's objects: chosen by measurement
    (hit@1 0.37 vs semantic 0.23 on 100 real graphs, benchmarks/reports/llm_quality.md)."""

    prefix_cache: str = "static"  # each decision runs the same evaluations whatever came before

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppCooccurrenceRanker

        return LlamaCppCooccurrenceRanker(self.llama_config(context))


@register_adapter("llamacpp-lgx", "ranker")
@dataclass(frozen=True)
class LlamaCppLGXConfig(_LlamaCppRankerConfig):
    """The LGX-style baseline: the LLM picks the seen *object* to approach (the paper's Table 3 row)."""

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppObjectRanker

        return LlamaCppObjectRanker(self.llama_config(context))


@register_adapter("llamacpp-likelihood", "ranker")
@dataclass(frozen=True)
class LlamaCppLikelihoodConfig(_LlamaCppRankerConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppLikelihoodRanker

        return LlamaCppLikelihoodRanker(self.llama_config(context))


_LVLM_MODE = flag("--lvlm-mode", "one LVLM query per object (the paper) or one per frame", choices=LVLM_MODES)


@register_adapter("llamacpp-vlm", "lvlm")
@dataclass(frozen=True)
class LlamaCppVLMConfig(AdapterConfig):
    model: str | None = field(default=None, metadata=flag(
        "--vlm-model", "local vision-language GGUF (path or registry name) for the llama.cpp LVLM", metavar="GGUF"))
    mmproj: str | None = field(default=None, metadata=flag("--mmproj", "the VLM's multimodal projector", metavar="GGUF"))
    family: str = field(default="llava", metadata=flag("--vlm-family", "chat handler family: llava, qwen2vl, smolvlm "
                                                                            "(tested); qwen25vl, llava16, moondream, ..."))
    mode: str = field(default="per_object", metadata=_LVLM_MODE)
    threads: int = field(default=2, metadata=_THREADS)
    is_model = True

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model or "", "lvlm"), "mmproj": (self.mmproj or "", "mmproj")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp import LlamaCppConfig, LlamaCppWorkspaceLVLM

        if not self.model or not self.mmproj:
            raise ConfigError(
                "the local backend's workspace LVLM needs a vision-language GGUF and its projector: "
                "--vlm-model PATH --mmproj PATH (e.g. Qwen2-VL-2B-Instruct or LLaVA-1.5; `hsgon models list` "
                "says where to get them), or use --perception oracle"
            )
        _mode(self.mode)
        _threads(self.threads, "--llm-threads")
        from hsgon_local.adapters.llamacpp.vlm import VLM_FAMILIES, check_vlm_files

        if self.family not in VLM_FAMILIES:
            raise ConfigError(f"--vlm-family must be one of {', '.join(sorted(VLM_FAMILIES))}, got {self.family!r}")
        model = resolve_model(self.model, "lvlm", "--vlm-model", "gguf")
        mmproj = resolve_model(self.mmproj, "mmproj", "--mmproj", "gguf")
        check_vlm_files(str(model), str(mmproj), self.family)  # a wrong pair fails now, not at the first query
        config = LlamaCppConfig(model_path=str(model), n_threads=self.threads, n_ctx=4096, seed=context.seed)
        return LlamaCppWorkspaceLVLM(config, str(mmproj), family=self.family, mode=self.mode)


def _mode(mode: str) -> None:
    if mode not in LVLM_MODES:
        raise ConfigError(f"--lvlm-mode must be one of {', '.join(LVLM_MODES)}, got {mode!r}")


# ---------------------------------------------------------------- OpenAI-compatible servers

_OPENAI_MODEL = flag("--openai-model", f"model name on the OpenAI-compatible server (default {DEFAULT_OPENAI_MODEL})")
_BASE_URL = flag("--base-url", "OpenAI-compatible server (default $OPENAI_BASE_URL, else api.openai.com)", metavar="URL")
_CACHE_DIR = flag("--cache-dir", "on-disk response cache for the openai backend", metavar="DIR")


@dataclass(frozen=True)
class _OpenAIConfig(AdapterConfig):
    model: str = field(default=DEFAULT_OPENAI_MODEL, metadata=_OPENAI_MODEL)
    base_url: str | None = field(default=None, metadata=_BASE_URL)
    cache_dir: str | None = field(default=None, metadata=_CACHE_DIR)
    timeout_s: float = 30.0
    max_retries: int = 3
    is_model = True

    def client_config(self) -> Any:
        from hsgon_local.adapters.openai import OpenAIClientConfig

        check_url(self.base_url)
        return OpenAIClientConfig(model=self.model, base_url=self.base_url, cache_dir=self.cache_dir,
                                  timeout_s=self.timeout_s, max_retries=self.max_retries)


def check_url(url: str | None) -> None:
    from urllib.parse import urlsplit

    if url is None:
        return
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ConfigError(f"--base-url must be an http(s) URL like http://127.0.0.1:8080/v1, got {redact_url(url)!r}")


def redact_url(url: str | None) -> str | None:
    """The URL without user name or password (what is printed and recorded anywhere)."""
    from urllib.parse import urlsplit, urlunsplit

    if url is None:
        return None
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparseable URL>"
    if "@" not in parts.netloc:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit((parts.scheme, host, parts.path, parts.query, parts.fragment))


@register_adapter("openai-llm", "ranker")
@dataclass(frozen=True)
class OpenAILLMConfig(_OpenAIConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openai import OpenAIRanker

        return OpenAIRanker(self.client_config())


@register_adapter("openai-lvlm", "lvlm")
@dataclass(frozen=True)
class OpenAILVLMConfig(_OpenAIConfig):
    mode: str = field(default="per_object", metadata=_LVLM_MODE)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openai import OpenAIWorkspaceLVLM

        _mode(self.mode)
        return OpenAIWorkspaceLVLM(self.client_config(), mode=self.mode)


# ---------------------------------------------------------------- transformers and OpenCLIP models (torch)
# LangSAM (GroundingDINO + SAM/SAM2), BLIP and OpenCLIP from local model folders (adapters/transformers_models.py,
# adapters/openclip.py). A model is a registry name (its folder found by the registry) or a folder path; the
# folder format "hf" lets resolve_model accept a directory. torch threads are process-wide (1 stays steady on a
# busy 2-core machine).

_TORCH_THREADS = flag("--torch-threads", "CPU threads for the torch models (LangSAM, BLIP, OpenCLIP; default 1)")
_BLIP_MODEL = flag("--blip-model", "BLIP model folder (path or registry name; default blip-itm-base-coco)", metavar="DIR")
_CLIP_MODEL = flag("--clip-model", "OpenCLIP model folder or checkpoint (path or registry name; default "
                   "openclip-vit-b-32)", metavar="PATH")
_CLIP_ARCH = flag("--clip-architecture", "OpenCLIP architecture of a bare checkpoint file (e.g. ViT-B-32); a "
                  "folder with open_clip_config.json needs none", metavar="NAME")


@register_adapter("langsam", "segmenter")
@dataclass(frozen=True)
class LangSamConfig(AdapterConfig):
    grounding_model: str = field(default="grounding-dino-tiny", metadata=flag(
        "--grounding-model", "GroundingDINO folder for the langsam segmenter (path or registry name)", metavar="DIR"))
    sam_model: str = field(default="sam2-hiera-tiny", metadata=flag(
        "--sam-model", "SAM or SAM2 folder for the langsam segmenter (path or registry name)", metavar="DIR"))
    box_threshold: float = 0.3  # LangSAM's default box threshold
    nms_iou: float = 0.5
    max_instances: int = 16  # boxes sent to SAM per frame, best first: bounds the mask decoder's cost
    threads: int = field(default=1, metadata=_TORCH_THREADS)
    is_model = True

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"grounding_model": (self.grounding_model, "grounding"), "sam_model": (self.sam_model, "segmenter")}

    def label(self) -> str:
        names = (str(m).rstrip("/").rsplit("/", 1)[-1] for m in (self.grounding_model, self.sam_model))
        return f"langsam ({' + '.join(names)})"

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers_models import LangSamSegmenter

        _fraction(self.box_threshold, "segmenter.box_threshold")
        _fraction(self.nms_iou, "segmenter.nms_iou")
        if not 1 <= self.max_instances <= 1000:
            raise ConfigError(f"segmenter.max_instances must be 1..1000, got {self.max_instances}")
        _threads(self.threads, "--torch-threads")
        grounding = resolve_model(self.grounding_model, "grounding", "--grounding-model", "hf")
        sam = resolve_model(self.sam_model, "segmenter", "--sam-model", "hf")
        return LangSamSegmenter(grounding, sam, box_threshold=self.box_threshold, nms_iou=self.nms_iou,
                                max_instances=self.max_instances, threads=self.threads)


@register_adapter("blip-text", "text_encoder")
@dataclass(frozen=True)
class BlipTextConfig(AdapterConfig):
    model: str = field(default="blip-itm-base-coco", metadata=_BLIP_MODEL)
    threads: int = field(default=1, metadata=_TORCH_THREADS)
    is_model = True

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers_models import BlipTextEncoder

        _threads(self.threads, "--torch-threads")
        return BlipTextEncoder(resolve_model(self.model, "text_encoder", "--blip-model", "hf"), threads=self.threads)


@register_adapter("openclip-text", "text_encoder")
@dataclass(frozen=True)
class OpenClipTextConfig(AdapterConfig):
    model: str = field(default="openclip-vit-b-32", metadata=_CLIP_MODEL)
    architecture: str | None = field(default=None, metadata=_CLIP_ARCH)
    threads: int = field(default=1, metadata=_TORCH_THREADS)
    is_model = True

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip import OpenClipTextEncoder

        _threads(self.threads, "--torch-threads")
        path = resolve_model(self.model, "text_encoder", "--clip-model", "hf")
        return OpenClipTextEncoder(path, architecture=self.architecture, threads=self.threads)


# Image encoders are not a run role yet (config.ROLES has no "image_encoder"): these two build the adapters for
# code and benchmarks (``BlipImageConfig().build(BuildContext())``) and are not registered.


@dataclass(frozen=True)
class BlipImageConfig(AdapterConfig):
    model: str = "blip-itm-base-coco"
    threads: int = 1

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers_models import BlipImageEncoder

        _threads(self.threads, "image_encoder.threads")
        return BlipImageEncoder(resolve_model(self.model, "text_encoder", "image_encoder.model", "hf"), threads=self.threads)


@dataclass(frozen=True)
class OpenClipImageConfig(AdapterConfig):
    model: str = "openclip-vit-b-32"
    architecture: str | None = None
    threads: int = 1

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip import OpenClipImageEncoder

        _threads(self.threads, "image_encoder.threads")
        path = resolve_model(self.model, "text_encoder", "image_encoder.model", "hf")
        return OpenClipImageEncoder(path, architecture=self.architecture, threads=self.threads)


# ---------------------------------------------------------------- perception models (real pixels)

_DETECTOR_MODEL = flag("--detector-model", "detector weights: a registry name or a path (.onnx; with --detector "
                       "ultralytics a local .pt)", metavar="FILE")
_DETECTOR_THRESHOLD = flag("--detector-threshold", "detector score threshold (default 0.25)")
_PERCEPTION_THREADS = flag("--perception-threads", "CPU threads for each ONNX perception model (default 1)")


@dataclass(frozen=True)
class _OnnxDetectorConfig(AdapterConfig):
    detector_class: ClassVar[str] = ""  # the adapter class in hsgon_local.adapters.onnx_detectors
    model: str = ""
    score_threshold: float = field(default=0.25, metadata=_DETECTOR_THRESHOLD)
    nms_iou: float = 0.45
    threads: int = field(default=1, metadata=_PERCEPTION_THREADS)
    max_detections: int = 100

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "detector")}

    def options(self) -> dict[str, Any]:
        if not 0.0 < self.score_threshold < 1.0 or not 0.0 < self.nms_iou <= 1.0:
            raise ConfigError("--detector-threshold must be in (0, 1) and detector.nms_iou in (0, 1]")
        _threads(self.threads, "--perception-threads")
        path = resolve_model(self.model, "detector", "--detector-model", "onnx")
        return {"model_path": path, "score_threshold": self.score_threshold, "nms_iou": self.nms_iou,
                "threads": self.threads, "max_detections": self.max_detections}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters import onnx_detectors

        return getattr(onnx_detectors, self.detector_class)(**self.options())


@register_adapter("centernet-onnx", "detector")
@dataclass(frozen=True)
class CenterNetConfig(_OnnxDetectorConfig):
    model: str = field(default="centernet-coco80", metadata=_DETECTOR_MODEL)
    detector_class: ClassVar[str] = "CenterNetDetector"


@register_adapter("nanodet-onnx", "detector")
@dataclass(frozen=True)
class NanoDetConfig(_OnnxDetectorConfig):
    model: str = field(default="nanodet-coco80", metadata=_DETECTOR_MODEL)
    detector_class: ClassVar[str] = "NanoDetDetector"


@register_adapter("yolo-onnx", "detector")
@dataclass(frozen=True)
class YoloOnnxConfig(_OnnxDetectorConfig):
    """The paper's detector: an Ultralytics YOLOv8/YOLO11 ONNX export the user brings (no trained weights ship)."""

    model: str = field(default="yolov8n", metadata=_DETECTOR_MODEL)
    max_detections: int = 300
    input_size: int = 640

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.onnx_detectors import YoloOnnxDetector

        return YoloOnnxDetector(**self.options(), input_size=self.input_size)


@register_adapter("ultralytics", "detector")
@dataclass(frozen=True)
class UltralyticsConfig(AdapterConfig):
    """An Ultralytics YOLO .pt checkpoint the user has, on PyTorch (extra torch): a local file only, never a name
    Ultralytics would download (adapters/ultralytics_pt.py)."""

    model: str = field(default="", metadata=_DETECTOR_MODEL)
    score_threshold: float = field(default=0.25, metadata=_DETECTOR_THRESHOLD)
    nms_iou: float = 0.45
    threads: int = field(default=1, metadata=_PERCEPTION_THREADS)
    max_detections: int = 300
    input_size: int = 640

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "detector")} if self.model else {}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.ultralytics_pt import UltralyticsDetector

        if not self.model:
            raise ConfigError("--detector ultralytics needs --detector-model PATH.pt (a local Ultralytics checkpoint)")
        if not 0.0 < self.score_threshold < 1.0 or not 0.0 < self.nms_iou <= 1.0:
            raise ConfigError("--detector-threshold must be in (0, 1) and detector.nms_iou in (0, 1]")
        _threads(self.threads, "--perception-threads")
        return UltralyticsDetector(self.model, score_threshold=self.score_threshold, nms_iou=self.nms_iou,
                                   max_detections=self.max_detections, input_size=self.input_size,
                                   threads=self.threads)


@register_adapter("support", "lvlm")
@dataclass(frozen=True)
class SupportNamerConfig(AdapterConfig):
    """Workspace names from 3-D support in depth, no VLM (2 cores); the depth range comes from the setting."""

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.support import SupportWorkspaceNamer

        return SupportWorkspaceNamer()


@register_adapter("depth-plane", "segmenter")
@dataclass(frozen=True)
class DepthPlaneConfig(AdapterConfig):
    """The named furniture's detection box cut down to its dominant horizontal plane in depth, and (with
    ``fitted_surfaces``) a segment for each surface the support namer fits under the frame's detections:
    COCO boxes no countertop, shelf or desk, the names the support namer gives most."""

    plane_tolerance: float = 0.03
    min_pixels: int = 20
    fitted_surfaces: bool = True

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.depth_plane import DepthPlaneSegmenter
        from hsgon_local.adapters.support import SupportWorkspaceNamer

        # Its own namer (the same constants as the ``support`` LVLM, so the same surfaces and names): the
        # roles are built one by one, so fitting a frame costs twice (~15 ms at 224 x 224) unless a caller
        # hands the LVLM's namer over (``segmenter.surfaces = lvlm``).
        surfaces = SupportWorkspaceNamer() if self.fitted_surfaces else None
        return DepthPlaneSegmenter(plane_tolerance=self.plane_tolerance, min_pixels=self.min_pixels, surfaces=surfaces)


# ---------------------------------------------------------------- the tables

RankerTable = dict[str, AdapterConfig]


def ranker_table(backend: str) -> RankerTable:
    """Which adapter serves each ranker choice on a backend."""
    common: RankerTable = {"semantic": SemanticConfig(), "nonhier": NonHierarchicalConfig(), "random": RandomConfig(),
                           "nearest": NearestConfig(), "oracle": OracleRankerConfig(), "vlfm": VLFMConfig()}
    if backend == "local":
        return {**common, "llm": LlamaCppLLMConfig(), "likelihood": LlamaCppLikelihoodConfig(),
                "cooccurrence": LlamaCppCooccurrenceConfig(), "lgx": LlamaCppLGXConfig()}
    if backend == "openai":
        return {**common, "llm": OpenAILLMConfig()}
    raise ConfigError(f"unknown backend {backend!r}")


def profile_lvlm(backend: str) -> AdapterConfig:
    """The model LVLM a backend names workspaces with (``--perception oracle-boxes``)."""
    return {"local": LlamaCppVLMConfig(), "openai": OpenAILVLMConfig()}[backend]


def _oracle(backend: str) -> dict[str, AdapterConfig | None]:
    return {"detector": OracleDetectorConfig(), "lvlm": OracleLVLMConfig(), "segmenter": OracleSegmenterConfig()}


def _oracle_boxes(backend: str) -> dict[str, AdapterConfig | None]:
    # simulator boxes and masks, but the backend's own LVLM names the workspaces from the frame
    return {"detector": OracleDetectorConfig(), "lvlm": None, "segmenter": OracleSegmenterConfig()}


def _models(backend: str) -> dict[str, AdapterConfig | None]:
    """Real pixels: the paper's cloud stack (YOLO + GPT-4o + LangSAM) or an open one for 2 cores."""
    if backend == "openai":
        return {"detector": YoloOnnxConfig(), "lvlm": OpenAILVLMConfig(), "segmenter": LangSamConfig(),
                "text_encoder": BlipTextConfig()}
    return {"detector": CenterNetConfig(), "lvlm": SupportNamerConfig(), "segmenter": DepthPlaneConfig()}


PERCEPTION_PRESETS: dict[str, Callable[[str], dict[str, AdapterConfig | None]]] = {
    "oracle": _oracle,
    "oracle-boxes": _oracle_boxes,
    "models": _models,
}


def _profile(backend: str) -> Callable[[], RunConfig]:
    def make() -> RunConfig:
        return RunConfig(backend=backend, perception="oracle", **_oracle(backend),  # type: ignore[arg-type]
                         text_encoder=MiniLMConfig(), ranker=SemanticConfig(), ranker_choice="semantic")

    return make


PROFILES: dict[str, Callable[[], RunConfig]] = {"local": _profile("local"), "openai": _profile("openai")}
