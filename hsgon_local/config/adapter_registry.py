"""The registry of adapter configs: the ``AdapterConfig`` base, ``register_adapter``, and where each built-in
adapter's config lives.

Every adapter family keeps its config beside its code (``hsgon_local/adapters/<family>/config.py``; the core's
own rankers in ``hsgon_local/ranking/config.py``, the oracle bound in ``hsgon_local/evaluation/oracle.py``) and
registers it by name with ``@register_adapter``. This module imports none of them: ``BUILTIN_CONFIG_MODULES``
says which module registers which name, and a name is imported the first time it is looked up, so a run
loads only the configs it names (a robot's ``RunConfig`` loads no benchmark or unused adapter's config).
Listing every adapter (``adapter_types``, the CLI's flags) loads them all. What this module refuses: an
unknown adapter, a field an adapter does not have, a value of the wrong type, non-finite numbers.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, get_type_hints

from hsgon_local.types.errors import UserError

ROLES = ("detector", "lvlm", "segmenter", "text_encoder", "ranker")
# Roles a run may leave out (None: not used). At None they are absent from the config's data, so a run that
# does not use one keeps the digest it had before the role existed.
OPTIONAL_ROLES = ("image_encoder",)
ALL_ROLES = ROLES + OPTIONAL_ROLES

# Which module registers which built-in adapter (the ``type`` key of its TOML table); a test checks that each
# module registers exactly these names. An adapter of your own registers itself when its module is imported.
BUILTIN_CONFIG_MODULES: dict[str, tuple[str, ...]] = {
    "hsgon_local.adapters.oracle.config": ("oracle-detector", "oracle-lvlm", "oracle-segmenter"),
    "hsgon_local.adapters.onnx.config": ("minilm", "centernet-onnx", "nanodet-onnx", "yolo-onnx"),
    "hsgon_local.adapters.depth.config": ("support", "depth-plane"),
    "hsgon_local.adapters.llamacpp.config": ("llamacpp-llm", "llamacpp-cooccurrence", "llamacpp-lgx",
                                             "llamacpp-likelihood", "llamacpp-vlm"),
    "hsgon_local.adapters.openai.config": ("openai-llm", "openai-lvlm"),
    "hsgon_local.adapters.transformers.config": ("langsam", "blip-text", "blip-image"),
    "hsgon_local.adapters.openclip.config": ("openclip-text", "openclip-image"),
    "hsgon_local.adapters.ultralytics.config": ("ultralytics",),
    "hsgon_local.ranking.config": ("semantic", "nonhier", "random", "nearest", "vlfm"),
    "hsgon_local.evaluation.oracle": ("oracle",),  # the oracle reference: only the episode runner fills it
}
_MODULE_OF = {name: module for module, names in BUILTIN_CONFIG_MODULES.items() for name in names}


class ConfigError(UserError, ValueError):
    """A configuration (file, flag or table) that can't be used; names the field and the fix."""


def flag(name: str, help: str, **extra: Any) -> dict[str, Any]:  # noqa: A002 - argparse's word
    """Field metadata: the command-line flag that sets this field in every adapter that declares it."""
    return {"flag": name, "help": help, **extra}


def bounds(low: float, high: float, **extra: Any) -> dict[str, Any]:
    """Field metadata: the closed range a number field takes (checked when the config is read, named by its field)."""
    return {"bounds": (low, high), **extra}


FLAGS_SOURCE = ("config", "command line")  # a RunConfig validated under these names was set by flags, not a file


def field_name(where: str, section: str, name: str, flag_name: str | None = None) -> str:
    """How a message names a field: the flag that sets it when the value came from the command line, else the
    file (or table) and the field (``run.toml: protocol.max_steps``)."""
    if where in FLAGS_SOURCE:
        return flag_name or f"{section}.{name}"
    return f"{where}: {section}.{name}"


def check_bounds(instance: Any, where: str, section: str) -> None:
    """Every number field of a config dataclass within its declared ``bounds``, every field with declared
    ``choices`` one of them."""
    for f in fields(instance):
        value = getattr(instance, f.name)
        if "choices" in f.metadata and value not in f.metadata["choices"]:
            raise ConfigError(f"{field_name(where, section, f.name, f.metadata.get('flag'))} must be one of "
                              f"{', '.join(f.metadata['choices'])}, got {str(value)[:40]!r}")
        if "bounds" not in f.metadata:
            continue
        low, high = f.metadata["bounds"]
        if not low <= value <= high:
            raise ConfigError(f"{field_name(where, section, f.name, f.metadata.get('flag'))} must be in "
                              f"[{low:g}, {high:g}], got {value!r}")


_REGISTRY: dict[str, type[AdapterConfig]] = {}


def register_adapter(name: str, role: str) -> Callable[[type[AdapterConfig]], type[AdapterConfig]]:
    """Register a config class under its adapter name (the ``type`` key of its TOML table)."""
    if role not in ALL_ROLES:
        raise ValueError(f"unknown role {role!r}")

    def decorate(cls: type[AdapterConfig]) -> type[AdapterConfig]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"adapter name {name!r} registered twice")
        cls.type_name, cls.role = name, role
        _REGISTRY[name] = cls
        return cls

    return decorate


def load_all_adapter_configs() -> dict[str, type[AdapterConfig]]:
    """Every registered config by name, the built-in ones imported first (for listings and the CLI's flags)."""
    for module in BUILTIN_CONFIG_MODULES:
        importlib.import_module(module)
    return dict(_REGISTRY)


def adapter_types(role: str | None = None) -> list[str]:
    return sorted(n for n, c in load_all_adapter_configs().items() if role is None or c.role == role)


def adapter_class(name: str, role: str | None = None, where: str = "") -> type[AdapterConfig]:
    """The config class registered under ``name`` (its module imported on first use)."""
    if name not in _REGISTRY and name in _MODULE_OF:
        importlib.import_module(_MODULE_OF[name])
    cls = _REGISTRY.get(name)
    if cls is None or (role is not None and cls.role != role):
        known = ", ".join(adapter_types(role))
        raise ConfigError(f"{where or 'config'}: unknown {role or 'adapter'} {name!r}; known: {known}")
    return cls


@dataclass(frozen=True)
class AdapterConfig:
    """Base of every adapter's config. Subclasses are frozen dataclasses of plain values."""

    type_name: ClassVar[str] = ""
    role: ClassVar[str] = ""

    def build(self, context: BuildContext) -> Any:
        raise NotImplementedError(f"{type(self).__name__}.build")

    def model_files(self) -> dict[str, tuple[str, str]]:
        """Model files this adapter loads: field -> (registry name or path, role word for messages)."""
        return {}

    def label(self) -> str:
        """A short human label: the adapter name, plus its model where it has one."""
        model = getattr(self, "model", None)
        return f"{self.type_name} ({short_model_name(model)})" if model else self.type_name

    def to_dict(self) -> dict[str, Any]:
        """As data; a field declared ``omit_at_default`` only when it is not at its default, so a field added later
        leaves every existing configuration's digest (and the committed results) as they were."""
        kept = [f for f in fields(self) if not (f.metadata.get("omit_at_default") and getattr(self, f.name) == f.default)]
        return {"type": self.type_name, **{f.name: getattr(self, f.name) for f in kept}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> AdapterConfig:
        known = {f.name: f for f in fields(cls)}
        hints = get_type_hints(cls)
        values = {}
        for key, value in data.items():
            if key == "type":
                continue
            if key not in known:
                raise ConfigError(f"{where}: {cls.type_name} has no field {key!r}; its fields: {', '.join(known) or 'none'}")
            values[key] = check_value(value, hints[key], f"{where}.{key}")
        return cls(**values)

    def with_field(self, name: str, value: Any) -> AdapterConfig:
        return replace(self, **{name: value})


class OneModel:
    """Mixin of a config whose adapter loads one model, its ``model`` field (a registry name or a path) of the
    registry role ``model_role``: its model name and model files from that field. A plain class, so a dataclass
    config that mixes it in declares (and orders) its fields itself."""

    model: str
    model_role: ClassVar[str]

    def model_name(self) -> str:
        return short_model_name(self.model)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, self.model_role)}


def short_model_name(model: str) -> str:
    """A model path or name as reports print it: its base name without ``.gguf``."""
    text = str(model).rstrip("/").rsplit("/", 1)[-1]
    return text.removesuffix(".gguf")


def check_value(value: Any, hint: Any, where: str) -> Any:
    """Coerce a TOML/flag value to a field's declared type, refusing what doesn't fit."""
    text = str(hint)
    optional = "None" in text
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where} must not be empty")
    if "bool" in text:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    if "float" in text:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if "int" in text:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be a whole number, got {value!r}")
        return value
    if "str" in text:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


@dataclass(frozen=True)
class BuildContext:
    """What adapters may need from the run when they are built: the shared text encoder and the seed."""

    text_encoder: Any = None
    seed: int = 0


# ---------------------------------------------------------------- checks and flags several families share


def check_fraction(value: float, where: str) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{where} must be in [0, 1], got {value}")


def check_threads(value: int, where: str) -> None:
    if not 1 <= value <= 256:
        raise ConfigError(f"{where} must be 1..256, got {value}")


# The room layer of a room-aware model ranker (docs/protocol.md, "The room layer"), each switch omitted from the digest
# at its default (the ranker's behaviour before the switch existed). HSG-ON-LLM's room level: on by default, as it was.
# The co-occurrence ranker's room prior is new: off by default, so its committed results (the living rooms segment
# into two rooms) stay as they were; on to use it. Semantic's is --room-weight.
ROOM_LAYER_CHOICES = ("on", "off")
ROOM_LAYER_FLAG = flag("--room-layer", "the LLM ranker's room layer (the room level of its dictionary with two rooms or "
                       "more): on (default) or off", choices=ROOM_LAYER_CHOICES, omit_at_default=True)
ROOM_PRIOR_FLAG = flag("--room-prior", "the co-occurrence ranker's room prior (each sentence names its workspace's "
                       "room when the open workspaces lie in two rooms or more): off (default) or on",
                       choices=ROOM_LAYER_CHOICES, omit_at_default=True)

def check_room_layer(value: str, flag_name: str = "--room-layer") -> bool:
    """Whether the room layer is on; anything but a declared choice is refused, naming the flag."""
    if value not in ROOM_LAYER_CHOICES:
        raise ConfigError(f"{flag_name} must be one of {', '.join(ROOM_LAYER_CHOICES)}, got {str(value)[:40]!r}")
    return value == "on"


LVLM_MODES = ("per_object", "batched")
LVLM_MODE_FLAG = flag("--lvlm-mode", "one LVLM query per object (the paper) or one per frame", choices=LVLM_MODES)


def check_lvlm_mode(mode: str) -> None:
    if mode not in LVLM_MODES:
        raise ConfigError(f"--lvlm-mode must be one of {', '.join(LVLM_MODES)}, got {mode!r}")


# the detectors (ONNX exports, Ultralytics checkpoints) share their flags
DETECTOR_MODEL_FLAG = flag("--detector-model", "detector weights: a registry name or a path (.onnx; with --detector "
                           "ultralytics a local .pt)", metavar="FILE")
DETECTOR_THRESHOLD_FLAG = flag("--detector-threshold", "detector score threshold (default 0.25)")
PERCEPTION_THREADS_FLAG = flag("--perception-threads", "CPU threads for each ONNX perception model (default 1)")


def check_detector_options(score_threshold: float, nms_iou: float, threads: int) -> None:
    if not 0.0 < score_threshold < 1.0 or not 0.0 < nms_iou <= 1.0:
        raise ConfigError("--detector-threshold must be in (0, 1) and detector.nms_iou in (0, 1]")
    check_threads(threads, "--perception-threads")

# torch threads are process-wide (1 stays steady on a busy 2-core machine): one flag for every torch model
TORCH_THREADS_FLAG = flag("--torch-threads", "CPU threads for the torch models (LangSAM, BLIP, OpenCLIP; default 1)")
