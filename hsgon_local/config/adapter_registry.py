"""The registry of adapter configs: the ``AdapterConfig`` base, ``register_adapter``, and where each built-in
adapter's config lives.

Every adapter family keeps its config beside its code (``hsgon_local/adapters/<family>/config.py``; the core's
own rankers in ``hsgon_local/ranking/config.py``, the oracle bound in ``hsgon_local/evaluation/oracle.py``) and
registers it by name with ``@register_adapter``. This module imports none of them: ``BUILTIN_CONFIG_MODULES``
says which module registers which name, and a name is imported the first time it is looked up, so a run
loads only the configs it names (a robot's ``RunConfig`` loads no benchmark or unused adapter's config).
Listing every adapter (``adapter_types``, the CLI's flags) loads them all. What this module refuses: an
unknown adapter, a field an adapter does not have, a value of the wrong type, non-finite numbers, a number outside
the range its field declares (``bounds``: checked however a config is made, named as the user wrote it).
"""

from __future__ import annotations

import importlib
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import Field, dataclass, fields, replace
from typing import Any, ClassVar, get_type_hints

import numpy as np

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


def bounds(low: float, high: float, unit: str = "", *, open_low: bool = False, open_high: bool = False,
           **extra: Any) -> dict[str, Any]:
    """Field metadata: the range a number field takes (closed unless ``open_low``/``open_high``; ``unit`` for
    messages). Declared once beside the field; every edge (a config file's field, a flag, a library call) checks it
    before any work, and a test checks that every number field of every config declares one."""
    return {"bounds": (low, high), "open": (open_low, open_high), "unit": unit, **extra}


FLAGS_SOURCE = ("config", "command line")  # a RunConfig validated under these names was set by flags, not a file


def field_name(where: str, section: str, name: str, flag_name: str | None = None) -> str:
    """How a message names a field: the flag that sets it when the value came from the command line, else the
    file (or table) and the field (``run.toml: protocol.max_steps``)."""
    if where in FLAGS_SOURCE:
        return flag_name or f"{section}.{name}"
    return f"{where}: {section}.{name}"


def range_words(f: Field[Any]) -> str:
    """A declared range as messages write it: ``1..256`` for whole numbers, ``(0, 1]`` for numbers, with its unit."""
    low, high = f.metadata["bounds"]
    open_low, open_high = f.metadata.get("open", (False, False))
    unit = f" {f.metadata['unit']}" if f.metadata.get("unit") else ""
    if "int" in str(f.type) and "float" not in str(f.type):
        return f"{low:d}..{high:d}{unit}"
    return f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}{unit}"


def range_problem(f: Field[Any], value: Any) -> str | None:
    """What is wrong with ``value`` for the number field ``f`` (the words after its name), or None."""
    if value is None and "None" in str(f.type):
        return None
    whole = "int" in str(f.type) and "float" not in str(f.type)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral if whole else numbers.Real):
        return f"must be {'a whole number' if whole else 'a number'} in {range_words(f)}, got {shown(value)}"
    low, high = f.metadata["bounds"]
    open_low, open_high = f.metadata.get("open", (False, False))
    number = as_float(value)
    inside = math.isfinite(number) and (low < number if open_low else low <= number) and (
        number < high if open_high else number <= high)
    return None if inside else f"must be {'' if whole else 'in '}{range_words(f)}, got {shown(value)}"


def shown(value: Any) -> str:
    """A value as a message quotes it: its repr, cut to 40 characters (a 400-digit number is not echoed whole)."""
    text = repr(plain_number(value))
    return text if len(text) <= 40 else f"{text[:37]}..."


def plain_number(value: Any) -> Any:
    """A numpy scalar as the Python number it holds (configs hold plain values: TOML, JSON and digests need them)."""
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def as_float(value: Any) -> float:
    """A number as a float; a whole number too large for one (a 400-digit TOML integer) is infinite."""
    try:
        return float(value)
    except OverflowError:
        return math.inf


def ranged_fields(cls: type) -> dict[str, Field[Any]]:
    return {f.name: f for f in fields(cls) if "bounds" in f.metadata}


def check_ranges(cls: type, values: Mapping[str, Any], name: Callable[[Field[Any]], str]) -> None:
    """Every given value of ``cls``'s number fields within its declared range; ``name`` says how to name a field."""
    for key, f in ranged_fields(cls).items():
        if key in values:
            problem = range_problem(f, values[key])
            if problem is not None:
                raise ConfigError(f"{name(f)} {problem}")


def check_bounds(instance: Any, where: str, section: str) -> None:
    """Every number field of a config dataclass within its declared ``bounds``, every field with declared
    ``choices`` one of them."""
    for f in fields(instance):
        value = getattr(instance, f.name)
        if "choices" in f.metadata and value not in f.metadata["choices"]:
            raise ConfigError(f"{field_name(where, section, f.name, f.metadata.get('flag'))} must be one of "
                              f"{', '.join(f.metadata['choices'])}, got {str(value)[:40]!r}")
    check_ranges(type(instance), {f.name: getattr(instance, f.name) for f in fields(instance)},
                 lambda f: field_name(where, section, f.name, f.metadata.get("flag")))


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

    def __post_init__(self) -> None:
        """However it is made (a file, a flag, a library call), a config holds plain numbers in their declared
        ranges: the edges name the user's file field or flag first; this names ``role.field`` for a library call."""
        for f in fields(self):
            value = getattr(self, f.name)
            if plain_number(value) is not value:
                object.__setattr__(self, f.name, plain_number(value))
        check_ranges(type(self), {f.name: getattr(self, f.name) for f in fields(self)},
                     lambda f: f"{type(self).__name__}.{f.name}")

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
        check_ranges(cls, values, lambda f: f"{where}.{f.name}")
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
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise ConfigError(f"{where} must be true or false, got {shown(value)}")
    if "float" in text:  # numpy scalars are numbers too (np.float32(0.3), np.int64(2))
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{where} must be a number, got {shown(value)}")
        if not math.isfinite(as_float(value)):
            raise ConfigError(f"{where} must be a finite number, got {shown(value)}")
        return float(value)
    if "int" in text:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{where} must be a whole number, got {shown(value)}")
        return int(value)
    if "str" in text:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {shown(value)}")
        return value
    return value


@dataclass(frozen=True)
class BuildContext:
    """What adapters may need from the run when they are built: the shared text encoder and the seed."""

    text_encoder: Any = None
    seed: int = 0


# ---------------------------------------------------------------- checks and flags several families share


FRACTION = bounds(0.0, 1.0)  # a rate or a threshold
THREADS = bounds(1, 256, "threads")
PIXELS = bounds(1, 1_000_000, "pixels")  # a pixel count (a 4096 x 4096 frame has 16.8 million)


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
DETECTOR_THRESHOLD_FLAG = flag("--detector-threshold", "detector score threshold (default 0.25)",
                               **bounds(0.0, 1.0, open_low=True, open_high=True))
DETECTOR_NMS_IOU = bounds(0.0, 1.0, open_low=True)
DETECTOR_MAX_DETECTIONS = bounds(1, 10_000, "detections")
DETECTOR_INPUT_SIZE = bounds(32, 4096, "pixels")
PERCEPTION_THREADS_FLAG = flag("--perception-threads", "CPU threads for the detector (default 2 for the ONNX "
                               "detectors, 1 for Ultralytics)", **THREADS)

# torch threads are process-wide (1 stays steady on a busy 2-core machine): one flag for every torch model
TORCH_THREADS_FLAG = flag("--torch-threads", "CPU threads for the torch models (LangSAM, BLIP, OpenCLIP; default 1)",
                          **THREADS)
