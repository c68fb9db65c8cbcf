"""Requantised copies of a registry GGUF: a q4_0 or q8_0 file in the user's model folder, recorded in
the user registry so the rankers can use it by name.

Q4_0 and Q8_0 have the simplest dot-product kernels in llama.cpp (the issue measured both ~35 %
faster than the shipped Q4_1 on a 730-token graph). Requantising an already quantised model loses
a little more quality than quantising from the original weights: the entry says what it was made
from, and benchmarks/reports/llm_quality.md measures hit@1 on both.

This module writes one file and one registry entry; it never downloads, and it refuses to
overwrite a recorded copy unless asked. ``llama_cpp`` is imported lazily (the ``llamacpp`` extra).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

from hsgon_local.models.locations import ENV_MODELS_DIR, models_dir
from hsgon_local.models.registry import (
    ModelEntry,
    Registry,
    is_user_recorded,
    load_registry,
    record_user_copy,
    user_models_dir,
)
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import check_writable_folder, replacing

QUANT_TYPES = {"q4_0": "LLAMA_FTYPE_MOSTLY_Q4_0", "q8_0": "LLAMA_FTYPE_MOSTLY_Q8_0"}


class QuantizeError(UserError):
    """A copy that can't be made: unknown model or type, not a GGUF LLM, a copy already there."""


@dataclass(frozen=True)
class QuantizedCopy:
    entry: ModelEntry
    path: Path
    registry_path: Path
    source_type: str  # the source file's quantisation, from its GGUF metadata (e.g. "Q4_1")


def copy_name(source: str, qtype: str) -> str:
    """``smollm2-135m-instruct-q4_1`` -> ``smollm2-135m-instruct-q4_1-requant-q4_0``."""
    return f"{source}-requant-{qtype}"


def file_type_name(model_path: Path) -> str:
    """The GGUF's quantisation (``general.file_type`` as llama.cpp names it), read without loading weights."""
    from hsgon_local.adapters.llamacpp.runtime import import_llama_cpp

    llama_cpp = import_llama_cpp()
    names = {getattr(llama_cpp, n): n.removeprefix("LLAMA_FTYPE_MOSTLY_") for n in dir(llama_cpp)
             if n.startswith("LLAMA_FTYPE_MOSTLY_")}
    llama = llama_cpp.Llama(model_path=str(model_path), vocab_only=True, verbose=False)
    try:
        value = llama.metadata.get("general.file_type")
    finally:
        llama.close()
    return names.get(int(value), f"file type {value}") if value is not None else "unknown"


def _run_quantize(source: Path, target: Path, qtype: str, threads: int) -> None:
    from hsgon_local.adapters.llamacpp.runtime import import_llama_cpp

    llama_cpp = import_llama_cpp()
    params = llama_cpp.llama_model_quantize_default_params()
    params.ftype = getattr(llama_cpp, QUANT_TYPES[qtype])
    params.nthread = threads
    params.allow_requantize = True  # the registry's GGUFs are already quantised
    status = llama_cpp.llama_model_quantize(str(source).encode(), str(target).encode(), ctypes.byref(params))
    if status != 0 or not target.is_file():
        raise QuantizeError(f"llama_model_quantize failed on {source} (status {status}); is it a llama.cpp GGUF?")


def writable_model_folder(folder: str | Path | None) -> Path:
    """The folder a quantised copy goes to (``folder``, else the user model folder), checked writable before any work
    and named as the user set it (``--folder``, ``$HSGON_MODELS_DIR``)."""
    base = Path(folder).expanduser() if folder is not None else user_models_dir()
    check_writable_folder(base, "--folder" if folder is not None else
                          f"${ENV_MODELS_DIR}" if models_dir() is not None else "the user model folder")
    return base


def quantize(
    name: str,
    qtype: str,
    registry: Registry | None = None,
    folder: str | Path | None = None,
    threads: int = 2,
    replace: bool = False,
) -> QuantizedCopy:
    """Write a ``qtype`` copy of registry model ``name`` into ``folder`` (default: the user's model
    folder) and record it in that folder's user registry; returns the new entry."""
    if qtype not in QUANT_TYPES:
        raise QuantizeError(f"--type {qtype!r}: choose one of {', '.join(QUANT_TYPES)}")
    registry = registry or load_registry()
    source = registry.get(name)
    if source.role not in ("llm", "lvlm") or source.format != "gguf":
        raise QuantizeError(
            f"model {name!r} is a {source.format} {source.role}: only GGUF language models can be requantised"
        )
    base = writable_model_folder(folder)
    new_name = copy_name(name, qtype)
    if not replace and is_user_recorded(new_name, base):
        raise QuantizeError(f"{new_name} is already recorded in {base}: use it by that name, or pass replace")
    source_path = source.resolve()
    source_type = file_type_name(source_path)
    target = base / new_name / f"{Path(source.file).stem.rsplit('.', 1)[0]}.{qtype.upper()}.gguf"
    target.parent.mkdir(parents=True, exist_ok=True)
    with replacing(target) as partial:  # an earlier copy stays whole until the new one is complete
        _run_quantize(source_path, partial, qtype, threads)
    entry, registry_path = record_user_copy(
        source, source_path, new_name, target, base, file_format="gguf", replace=replace,
        description=(f"{name} requantised from {source_type} to {qtype.upper()} on this machine (requantising a "
                     "quantised model costs some quality: see benchmarks/reports/llm_quality.md)"),
        conversion=f"hsgon models quantize {name} --type {qtype}", notes=f", requantised from {source_type}",
    )
    return QuantizedCopy(entry, target, registry_path, source_type)
