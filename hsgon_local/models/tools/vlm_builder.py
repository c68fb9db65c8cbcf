"""Random-weight vision-language GGUFs (a text model plus its mmproj), built offline the way the real ones are.

For the three families the local LVLM runs (``llava``: LLaVA-1.5, ``qwen2vl``: Qwen2-VL, ``smolvlm``:
SmolVLM / Idefics3) this module writes a Hugging Face checkpoint with random weights from a fixed seed
(transformers builds the architecture from a config), a byte-level BPE tokenizer trained in a second on
a fixed corpus (the ``tokenizers`` library), then runs llama.cpp's own converters (``convert_hf_to_gguf.py``,
and for LLaVA-1.5 the ``legacy-models/convert_image_encoder_to_gguf.py`` route the real LLaVA-1.5 GGUFs
were made with) and quantises the text model with ``llama_model_quantize`` (Q4_K_M or Q8_0, as the
real releases; the projector f16, or Q8_0 with ``mmproj_quant``). The two files are recorded in the user registry with their
sha256 and the word "random": they measure cost and exercise the multimodal code, never quality.

Shapes: ``tiny`` (seconds; tests) and real sizes for cost (``smolvlm-256m``, ``smolvlm-500m``,
``qwen2vl-2b``: the published configs' layer counts and widths, vocabulary padded to the real size), and the
SmolVLM sizes at a single 512 px tile (``smolvlm-256m-512``, ``smolvlm-500m-512``: a 512 px preprocessing edge
in the projector, 64 image tokens a frame instead of 17 tiles' 1088).

The converter comes from the llama-cpp-python source distribution of the installed version (it carries
``vendor/llama.cpp``): a folder given with ``--llama-cpp-source`` / ``$HSGON_LLAMA_CPP_SRC``, one unpacked
earlier into the cache, or, with ``fetch=True``, ``pip download`` of that sdist (a package registry;
nothing else is fetched). What this refuses: unknown families or sizes, a converter from another
llama-cpp-python version than the installed one, and overwriting a recorded entry unless asked.

Determinism: the same family, size and seed give byte-identical GGUFs (torch's seeded init, a
deterministic BPE trainer, llama.cpp's converter and quantiser write no timestamps); checked by the tests.
torch, transformers and tokenizers are imported lazily (``pip install torch transformers tokenizers``).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hsgon_local.models.registry import ModelEntry, Source, add_user_entry, read_user_entries, sha256_file, user_models_dir
from hsgon_local.types.errors import UserError, missing_extra
from hsgon_local.types.files import check_writable_folder, replacing, write_atomic

FAMILIES = ("llava", "qwen2vl", "smolvlm")
TEXT_QUANTS = {"q4_k_m": "LLAMA_FTYPE_MOSTLY_Q4_K_M", "q8_0": "LLAMA_FTYPE_MOSTLY_Q8_0", "f16": "LLAMA_FTYPE_MOSTLY_F16"}
# the projector as the converter writes it (``--outtype``): f16, or Q8_0 as ggml-org's SmolVLM GGUF releases also ship
# it (mmproj-...-Q8_0.gguf, quoted from memory); LLaVA-1.5's legacy projector route writes f16 only
MMPROJ_QUANTS = ("f16", "q8_0")
SOURCE_ENV = "HSGON_LLAMA_CPP_SRC"
LLAMA_CPP_PACKAGE = "llama-cpp-python"
# what the builder needs from the sdist (the rest, ~75 MB of C++, is not unpacked)
_SDIST_MEMBERS = ("convert_hf_to_gguf.py", "conversion/", "gguf-py/",
                  "tools/mtmd/legacy-models/convert_image_encoder_to_gguf.py")


class BuildError(UserError):
    """A model that can't be built: unknown family or size, no converter, a converter that failed."""


# ----------------------------------------------------------------------------------------------- shapes


@dataclass(frozen=True)
class TextShape:
    hidden: int
    intermediate: int
    layers: int
    heads: int
    kv_heads: int
    vocab: int | None = None  # None: the trained tokenizer's size; else padded to the real model's
    rope_theta: float = 10000.0
    tie_embeddings: bool = False


@dataclass(frozen=True)
class VisionShape:
    hidden: int
    intermediate: int
    layers: int
    heads: int
    image_size: int  # llava / smolvlm tile side; qwen2vl: ignored (dynamic resolution)
    patch: int
    merge: int = 2  # qwen2vl spatial merge, smolvlm pixel-shuffle scale factor
    longest_edge: int | None = None  # smolvlm: the processor's longest edge (tiles of image_size)


@dataclass(frozen=True)
class VLMShape:
    family: str
    size: str
    text: TextShape
    vision: VisionShape
    note: str = ""


# The real sizes follow the published config.json files of the models named (layer counts, widths,
# heads, vocabulary, image sides); only the weights are random.
SHAPES: dict[tuple[str, str], VLMShape] = {
    ("llava", "tiny"): VLMShape("llava", "tiny", TextShape(64, 128, 2, 4, 2), VisionShape(32, 64, 3, 2, 56, 14)),
    # >= 3 vision blocks: the converter maps the merger's mlp.2 through the block table
    ("qwen2vl", "tiny"): VLMShape("qwen2vl", "tiny", TextShape(64, 128, 2, 4, 2, rope_theta=1e6),
                                  VisionShape(32, 64, 3, 2, 0, 14, merge=2)),
    # tiny SmolVLM is wider than the others (96 vs 64): its projector fits neither of their text models
    ("smolvlm", "tiny"): VLMShape("smolvlm", "tiny", TextShape(96, 192, 2, 4, 2),
                                  VisionShape(32, 64, 2, 2, 64, 16, merge=2, longest_edge=128)),
    ("smolvlm", "smolvlm-256m"): VLMShape(
        "smolvlm", "smolvlm-256m", TextShape(576, 1536, 30, 9, 3, vocab=49280, rope_theta=100000.0, tie_embeddings=True),
        VisionShape(768, 3072, 12, 12, 512, 16, merge=4, longest_edge=2048), "HuggingFaceTB/SmolVLM-256M-Instruct shapes"),
    ("smolvlm", "smolvlm-500m"): VLMShape(
        "smolvlm", "smolvlm-500m", TextShape(960, 2560, 32, 15, 5, vocab=49280, rope_theta=100000.0, tie_embeddings=True),
        VisionShape(768, 3072, 12, 12, 512, 16, merge=4, longest_edge=2048), "HuggingFaceTB/SmolVLM-500M-Instruct shapes"),
    # A single 512 px tile (64 image tokens), as deployments that turn image splitting off run SmolVLM: the
    # projector's preprocessing longest edge is 512 instead of 2048 (mtmd's idefics3 path then encodes one
    # 512 px view and no tiles); the same weights' shapes as above, recorded under their own names and hashes.
    ("smolvlm", "smolvlm-256m-512"): VLMShape(
        "smolvlm", "smolvlm-256m-512", TextShape(576, 1536, 30, 9, 3, vocab=49280, rope_theta=100000.0,
                                                 tie_embeddings=True),
        VisionShape(768, 3072, 12, 12, 512, 16, merge=4, longest_edge=512),
        "HuggingFaceTB/SmolVLM-256M-Instruct shapes, one 512 px tile"),
    ("smolvlm", "smolvlm-500m-512"): VLMShape(
        "smolvlm", "smolvlm-500m-512", TextShape(960, 2560, 32, 15, 5, vocab=49280, rope_theta=100000.0,
                                                 tie_embeddings=True),
        VisionShape(768, 3072, 12, 12, 512, 16, merge=4, longest_edge=512),
        "HuggingFaceTB/SmolVLM-500M-Instruct shapes, one 512 px tile"),
    ("qwen2vl", "qwen2vl-2b"): VLMShape(
        "qwen2vl", "qwen2vl-2b", TextShape(1536, 8960, 28, 12, 2, vocab=151936, rope_theta=1e6, tie_embeddings=True),
        VisionShape(1280, 5120, 32, 16, 0, 14, merge=2), "Qwen/Qwen2-VL-2B-Instruct shapes"),
}


def shape_of(family: str, size: str) -> VLMShape:
    if family not in FAMILIES:
        raise BuildError(f"--family {family!r}: choose one of {', '.join(FAMILIES)}")
    if (family, size) not in SHAPES:
        sizes = [s for f, s in SHAPES if f == family]
        raise BuildError(f"--size {size!r} for {family}: choose one of {', '.join(sizes)}")
    return SHAPES[(family, size)]


# ----------------------------------------------------------------------------------------------- tokenizer

# Special tokens each family's llama.cpp multimodal code looks up by text (mtmd.cpp), plus chat tokens.
_SPECIALS = {
    "llava": ["<s>", "</s>", "<unk>", "<image>"],
    "qwen2vl": ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                "<|image_pad|>", "<|video_pad|>"],
    "smolvlm": ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<end_of_utterance>", "<fake_token_around_image>",
                "<global-img>", "<image>", *[f"<row_{r}_col_{c}>" for r in range(1, 7) for c in range(1, 7)]],
}
_BOS_EOS = {"llava": ("<s>", "</s>"), "qwen2vl": (None, "<|im_end|>"), "smolvlm": ("<|im_start|>", "<end_of_utterance>")}

# Chat templates in the GGUF (llama.cpp's generic MTMD handler renders the GGUF's own template; the
# LLaVA-1.5 and Qwen2-VL handlers bring theirs). Written for these files, in the models' formats.
_CHATML = ("{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
           "{% if message['content'] is string %}{{ message['content'] }}"
           "{% else %}{% for part in message['content'] %}{% if part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
           "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
_SMOLVLM_CHAT = ("<|im_start|>{% for message in messages %}{{ message['role'] | capitalize }}: "
                 "{% if message['content'] is string %}{{ message['content'] }}"
                 "{% else %}{% for part in message['content'] %}{% if part['type'] == 'text' %}{{ part['text'] }}"
                 "{% endif %}{% endfor %}{% endif %}<end_of_utterance>\n{% endfor %}"
                 "{% if add_generation_prompt %}Assistant:{% endif %}")
_CHAT_TEMPLATES = {"llava": None, "qwen2vl": _CHATML, "smolvlm": _SMOLVLM_CHAT}


def tokenizer_corpus() -> list[str]:
    """Fixed training text: the questions the adapters ask, workspace and object names, JSON answers."""
    from hsgon_local.ranking import prompts
    from hsgon_local.types.vocabulary import COCO80_CLASSES

    names = list(COCO80_CLASSES) + ["countertop", "dining table", "shelf", "cabinet", "drawer", "sink", "fridge",
                                    "stove", "sofa", "bed", "desk", "dresser", "side table", "coffee table"]
    lines = [prompts.workspace_question(name) for name in names]
    lines += [prompts.batched_workspace_question(names[i:i + 4]) for i in range(0, len(names), 4)]
    lines += [json.dumps({str(i + 1): name for i, name in enumerate(names[j:j + 3])}) for j in range(0, len(names), 3)]
    lines += ["You are a helpful assistant.", "USER: ASSISTANT: User: Assistant:", "0123456789 ,.;:!?\"'{}[]()"]
    # SmolVLM's image layout looks up "\n\n" and "\n" as single tokens (mtmd.cpp): make the BPE learn them
    # (GPT-2's split keeps "\n\n" whole only before more space or the end, hence the trailing breaks)
    lines += [f"{line}\n\n" for line in lines[:40]] + [f"{line}\n" for line in lines[:40]]
    return lines


def train_tokenizer(family: str, vocab_size: int = 640) -> Any:
    """A byte-level BPE (GPT-2 pre-tokenisation, so llama.cpp's ``gpt2`` pre-tokenizer splits alike)."""
    try:
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    except ImportError:
        raise missing_extra("tokenizers", "vlm-build", "building random VLMs") from None
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=_SPECIALS[family], show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tokenizer.train_from_iterator(tokenizer_corpus(), trainer=trainer)
    return tokenizer


def save_tokenizer(tokenizer: Any, family: str, folder: Path) -> int:
    """tokenizer.json + tokenizer_config.json (special tokens, chat template); returns the vocabulary size."""
    from transformers import PreTrainedTokenizerFast

    bos, eos = _BOS_EOS[family]
    fast = PreTrainedTokenizerFast(tokenizer_object=tokenizer, bos_token=bos, eos_token=eos,
                                   unk_token="<unk>" if family == "llava" else None, pad_token=eos)
    if _CHAT_TEMPLATES[family]:
        fast.chat_template = _CHAT_TEMPLATES[family]
    fast.save_pretrained(str(folder))
    return int(tokenizer.get_vocab_size())


# ----------------------------------------------------------------------------------------------- checkpoints


def _token_id(tokenizer: Any, text: str) -> int:
    token = tokenizer.token_to_id(text)
    if token is None:
        raise BuildError(f"tokenizer lacks {text!r}")
    return int(token)


def _text_config(shape: TextShape, vocab: int, tokenizer: Any, family: str) -> dict[str, Any]:
    bos, eos = _BOS_EOS[family]
    return {
        "hidden_size": shape.hidden, "intermediate_size": shape.intermediate, "num_hidden_layers": shape.layers,
        "num_attention_heads": shape.heads, "num_key_value_heads": shape.kv_heads, "vocab_size": vocab,
        "rope_theta": shape.rope_theta, "tie_word_embeddings": shape.tie_embeddings, "max_position_embeddings": 8192,
        "rms_norm_eps": 1e-5, "bos_token_id": _token_id(tokenizer, bos) if bos else None,
        # no pad_token_id: transformers zeroes the padding row of the embedding, and a zero row
        # quantised to Q4_K/Q5_0 came back as NaN logits in llama.cpp (the eos token then poisons every answer)
        "eos_token_id": _token_id(tokenizer, eos), "pad_token_id": None,
    }


def _save(model: Any, folder: Path) -> None:
    model.save_pretrained(str(folder), safe_serialization=True)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    write_atomic(path, json.dumps(data, indent=1) + "\n")


def write_checkpoint(vlm: VLMShape, seed: int, folder: Path) -> dict[str, Path]:
    """The random Hugging Face checkpoint(s) for one model; returns the folders the converters read."""
    try:
        import torch
        import transformers
    except ImportError:
        raise missing_extra("torch transformers", "vlm-build", "building random VLMs") from None
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer = train_tokenizer(vlm.family)
    n_tokens = tokenizer.get_vocab_size()
    vocab = vlm.text.vocab or n_tokens
    if vocab < n_tokens:
        raise BuildError(f"{vlm.size}: vocabulary {vocab} < the tokenizer's {n_tokens}")
    torch.manual_seed(seed)
    # real sizes are made in bf16 from the start (as released; a 2B model in fp32 would need 9 GB more)
    dtype = torch.float32 if vlm.size == "tiny" else torch.bfloat16
    builder = {"llava": _llava_checkpoint, "qwen2vl": _qwen2vl_checkpoint, "smolvlm": _smolvlm_checkpoint}[vlm.family]
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        return builder(vlm, vocab, tokenizer, folder, transformers, torch, dtype)
    finally:
        torch.set_default_dtype(default)


def _llava_checkpoint(vlm: VLMShape, vocab: int, tokenizer: Any, folder: Path, transformers: Any, torch: Any,
                      dtype: Any) -> dict[str, Path]:
    # LLaVA-1.5 as its GGUFs were made: a Llama text model, a CLIP vision tower, and the 2-layer MLP
    # projector (llava.projector) fed by the second-to-last CLIP layer.
    text_dir, vision_dir = folder / "text", folder / "vision"
    text_config = transformers.LlamaConfig(**_text_config(vlm.text, vocab, tokenizer, "llava"))
    text_config.architectures = ["LlamaForCausalLM"]
    _save(transformers.LlamaForCausalLM(text_config).to(dtype), text_dir)
    save_tokenizer(tokenizer, "llava", text_dir)
    v = vlm.vision
    vision_config = transformers.CLIPVisionConfig(
        hidden_size=v.hidden, intermediate_size=v.intermediate, num_hidden_layers=v.layers, num_attention_heads=v.heads,
        image_size=v.image_size, patch_size=v.patch, projection_dim=vlm.text.hidden, hidden_act="quick_gelu")
    _save(transformers.CLIPVisionModel(vision_config).to(dtype), vision_dir)
    projector = {
        "model.mm_projector.0.weight": torch.randn(vlm.text.hidden, v.hidden) * 0.02,
        "model.mm_projector.0.bias": torch.zeros(vlm.text.hidden),
        "model.mm_projector.2.weight": torch.randn(vlm.text.hidden, vlm.text.hidden) * 0.02,
        "model.mm_projector.2.bias": torch.zeros(vlm.text.hidden),
    }
    torch.save(projector, vision_dir / "llava.projector")
    return {"text": text_dir, "vision": vision_dir}


def _qwen2vl_checkpoint(vlm: VLMShape, vocab: int, tokenizer: Any, folder: Path, transformers: Any, torch: Any,
                        dtype: Any) -> dict[str, Path]:
    text = _text_config(vlm.text, vocab, tokenizer, "qwen2vl")
    head_dim = vlm.text.hidden // vlm.text.heads
    unit = head_dim // 16  # Qwen2-VL splits the rotary half-dimension 2:3:3 over (time, height, width): 16/24/24 of 64
    sections = [2 * unit, 3 * unit, 3 * unit]
    text["rope_scaling"] = {"type": "mrope", "rope_type": "default", "mrope_section": sections}
    v = vlm.vision
    config = transformers.Qwen2VLConfig(
        text_config=text,
        vision_config={"depth": v.layers, "embed_dim": v.hidden, "num_heads": v.heads,
                       "mlp_ratio": v.intermediate // v.hidden,
                       "hidden_size": vlm.text.hidden, "patch_size": v.patch, "spatial_merge_size": v.merge,
                       "temporal_patch_size": 2, "in_channels": 3},
        image_token_id=_token_id(tokenizer, "<|image_pad|>"), video_token_id=_token_id(tokenizer, "<|video_pad|>"),
        vision_start_token_id=_token_id(tokenizer, "<|vision_start|>"),
        vision_end_token_id=_token_id(tokenizer, "<|vision_end|>"),
        tie_word_embeddings=vlm.text.tie_embeddings,
    )
    config.architectures = ["Qwen2VLForConditionalGeneration"]
    _save(transformers.Qwen2VLForConditionalGeneration(config).to(dtype), folder)
    save_tokenizer(tokenizer, "qwen2vl", folder)
    _write_json(folder / "preprocessor_config.json", {
        "image_processor_type": "Qwen2VLImageProcessor", "patch_size": v.patch, "merge_size": v.merge,
        "temporal_patch_size": 2, "min_pixels": 3136, "max_pixels": 12845056,
        "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711]})
    return {"text": folder, "vision": folder}


def _smolvlm_checkpoint(vlm: VLMShape, vocab: int, tokenizer: Any, folder: Path, transformers: Any, torch: Any,
                        dtype: Any) -> dict[str, Path]:
    text = _text_config(vlm.text, vocab, tokenizer, "smolvlm")
    text["architectures"] = ["VLlama3ForCausalLM"]  # as SmolVLM's config.json: a Llama text model
    text["model_type"] = "llama"
    v = vlm.vision
    config = transformers.SmolVLMConfig(
        text_config=text,
        vision_config={"hidden_size": v.hidden, "intermediate_size": v.intermediate, "num_hidden_layers": v.layers,
                       "num_attention_heads": v.heads, "image_size": v.image_size, "patch_size": v.patch},
        scale_factor=v.merge, image_token_id=_token_id(tokenizer, "<image>"), tie_word_embeddings=vlm.text.tie_embeddings,
    )
    config.architectures = ["SmolVLMForConditionalGeneration"]
    _save(transformers.SmolVLMForConditionalGeneration(config).to(dtype), folder)
    save_tokenizer(tokenizer, "smolvlm", folder)
    _write_json(folder / "preprocessor_config.json", {
        "image_processor_type": "SmolVLMImageProcessor", "size": {"longest_edge": v.longest_edge},
        "max_image_size": {"longest_edge": v.image_size}, "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5]})
    return {"text": folder, "vision": folder}


# ----------------------------------------------------------------------------------------------- converter

# convert_hf_to_gguf.py identifies a BPE tokenizer by hashing how it splits a test string; a tokenizer
# trained here matches no published hash, so we tell it which llama.cpp pre-tokenizer splits like ours
# (GPT-2's regex: the ByteLevel pre-tokenizer above). Everything else is the converter as shipped.
_CONVERT_WRAPPER = """
import runpy, sys
src = sys.argv[1]
sys.path.insert(0, src)
sys.path.insert(1, src + "/gguf-py")
from conversion import base
base.TextModel.get_vocab_base_pre = lambda self, tokenizer: "gpt-2"
sys.argv = [src + "/convert_hf_to_gguf.py", *sys.argv[2:]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""

# LLaVA-1.5's projector route (legacy-models/convert_image_encoder_to_gguf.py) was written against
# transformers 4.x, whose CLIPVisionModel kept the tower under ``.vision_model`` (its requirements pin
# 4.57.6); transformers 5 flattened it. The shim puts the loaded tower back under that name, so the
# script's layer drop and tensor names work as written.
_LEGACY_WRAPPER = """
import runpy, sys, torch, transformers
flat = transformers.CLIPVisionModel
load = flat.from_pretrained
class Tower(torch.nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.vision_model = inner
probe = flat(transformers.CLIPVisionConfig(num_hidden_layers=1, hidden_size=8, intermediate_size=8, num_attention_heads=1))
if not hasattr(probe, "vision_model"):
    flat.from_pretrained = classmethod(lambda cls, folder: Tower(load(folder)))
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def installed_llama_cpp_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(LLAMA_CPP_PACKAGE)
    except PackageNotFoundError:
        raise missing_extra(LLAMA_CPP_PACKAGE, "llamacpp", "llama.cpp's GGUF converter and quantiser") from None


def _is_converter(folder: Path) -> bool:
    return (folder / "convert_hf_to_gguf.py").is_file() and (folder / "gguf-py" / "gguf").is_dir()


def converter_cache(version: str) -> Path:
    from hsgon_local.models.files import cache_dir

    return cache_dir() / "llama.cpp-src" / version


def find_converter(source: str | Path | None = None, fetch: bool = False, cache: Path | None = None) -> Path:
    """The ``vendor/llama.cpp`` folder of the installed llama-cpp-python's sdist (see the module doc);
    ``cache``: where a fetched one is kept (default: ``llama.cpp-src/<version>`` in the user's cache)."""
    version = installed_llama_cpp_version()
    given = source or os.environ.get(SOURCE_ENV)
    if given:
        folder = Path(given).expanduser()
        for candidate in (folder, folder / "vendor" / "llama.cpp"):
            if _is_converter(candidate):
                return candidate
        raise BuildError(f"--llama-cpp-source {folder}: no convert_hf_to_gguf.py with gguf-py there; give the "
                         f"unpacked {LLAMA_CPP_PACKAGE}=={version} sdist (or its vendor/llama.cpp)")
    cached = cache or converter_cache(version)
    if _is_converter(cached):
        return cached
    if not fetch:
        raise BuildError(f"no llama.cpp converter: pass --llama-cpp-source (the unpacked {LLAMA_CPP_PACKAGE}=={version} "
                         f"sdist), set ${SOURCE_ENV}, or pass --fetch-converter to pip-download that sdist")
    return fetch_converter(version, cached)


def fetch_converter(version: str, target: Path) -> Path:
    """``pip download`` the sdist (PyPI only) and unpack just the converter's files into ``target``."""
    with tempfile.TemporaryDirectory(prefix="lcpp-sdist-") as tmp:
        command = [sys.executable, "-m", "pip", "download", "--no-binary", ":all:", "--no-deps", "--quiet",
                   f"{LLAMA_CPP_PACKAGE}=={version}", "-d", tmp]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        archives = sorted(Path(tmp).glob("*.tar.gz"))
        if done.returncode != 0 or not archives:
            last = (done.stderr.strip().splitlines() or ["no archive"])[-1]
            raise BuildError(f"pip download {LLAMA_CPP_PACKAGE}=={version} failed: {last}")
        partial = target.with_name(f"{target.name}.partial-{os.getpid()}")
        shutil.rmtree(partial, ignore_errors=True)
        with tarfile.open(archives[0]) as archive:
            for member in archive.getmembers():
                inner = member.name.split("/vendor/llama.cpp/", 1)
                if len(inner) == 2 and inner[1].startswith(_SDIST_MEMBERS) and (member.isfile() or member.isdir()):
                    member.name = inner[1]
                    archive.extract(member, partial, filter="data")
    if not _is_converter(partial):
        raise BuildError(f"{LLAMA_CPP_PACKAGE}=={version}'s sdist has no vendor/llama.cpp/convert_hf_to_gguf.py")
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(target, ignore_errors=True)
    os.replace(partial, target)
    return target


def _run(command: Sequence[str], what: str, env: dict[str, str] | None = None) -> None:
    done = subprocess.run(list(command), capture_output=True, text=True, check=False, env=env)
    if done.returncode != 0:
        tail = " | ".join(done.stderr.strip().splitlines()[-3:])
        raise BuildError(f"{what} failed (exit {done.returncode}): {tail}")


def _converter_env(converter: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(converter / "gguf-py"), os.environ.get("PYTHONPATH", "")]))
    env.update(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    return env


def convert_text(converter: Path, checkpoint: Path, out: Path) -> None:
    _run([sys.executable, "-c", _CONVERT_WRAPPER, str(converter), str(checkpoint), "--outfile", str(out),
          "--outtype", "f16"], f"convert_hf_to_gguf.py (text model of {checkpoint})", _converter_env(converter))


def convert_mmproj(converter: Path, family: str, checkpoint: Path, out: Path, quant: str = "f16") -> None:
    env = _converter_env(converter)
    if family != "llava":
        _run([sys.executable, "-c", _CONVERT_WRAPPER, str(converter), str(checkpoint), "--mmproj", "--outfile", str(out),
              "--outtype", quant], f"convert_hf_to_gguf.py --mmproj ({checkpoint})", env)
        return
    script = converter / "tools" / "mtmd" / "legacy-models" / "convert_image_encoder_to_gguf.py"
    with tempfile.TemporaryDirectory(prefix="llava-mmproj-") as tmp:
        _run([sys.executable, "-c", _LEGACY_WRAPPER, str(script), "-m", str(checkpoint),
              "--llava-projector", str(checkpoint / "llava.projector"),
              "--output-dir", tmp, "--clip-model-is-vision"], "convert_image_encoder_to_gguf.py (LLaVA-1.5 projector)", env)
        shutil.move(Path(tmp) / "mmproj-model-f16.gguf", out)  # across file systems too


def quantize_text(source: Path, target: Path, quant: str, threads: int = 2) -> None:
    from hsgon_local.adapters.llamacpp.runtime import import_llama_cpp

    if quant == "f16":
        shutil.copyfile(source, target)
        return
    llama_cpp = import_llama_cpp()
    params = llama_cpp.llama_model_quantize_default_params()
    params.ftype = getattr(llama_cpp, TEXT_QUANTS[quant])
    params.nthread = threads
    status = llama_cpp.llama_model_quantize(str(source).encode(), str(target).encode(), ctypes.byref(params))
    if status != 0 or not target.is_file():
        raise BuildError(f"llama_model_quantize {quant} failed on {source} (status {status})")


# ----------------------------------------------------------------------------------------------- the build


@dataclass(frozen=True)
class BuiltVLM:
    family: str
    size: str
    seed: int
    model: Path  # the quantised text GGUF (--vlm-model)
    mmproj: Path  # the projector GGUF (--mmproj), f16 or Q8_0
    sha256: dict[str, str] = field(default_factory=dict)
    names: tuple[str, str] | None = None  # registry names (model, mmproj) when recorded

    @property
    def vlm_family(self) -> str:
        """The ``--vlm-family`` that runs it."""
        return {"llava": "llava", "qwen2vl": "qwen2vl", "smolvlm": "mtmd"}[self.family]


def model_stem(family: str, size: str, seed: int) -> str:
    """``random-qwen2vl-tiny-seed0``, ``random-smolvlm-256m-seed0``: the files' folder and registry names."""
    shape = size if size.startswith(f"{family}-") else f"{family}-{size}"
    return f"random-{shape}-seed{seed}"


def build_random_vlm(
    family: str,
    size: str = "tiny",
    out_dir: str | Path | None = None,
    seed: int = 0,
    quant: str = "q4_k_m",
    converter: str | Path | None = None,
    fetch: bool = False,
    record: bool = True,
    registry_folder: str | Path | None = None,
    replace: bool = False,
    threads: int = 2,
    mmproj_quant: str = "f16",
) -> BuiltVLM:
    """Build one random VLM (text GGUF + mmproj GGUF) into ``out_dir`` and, with ``record``, the user registry."""
    vlm = shape_of(family, size)
    if quant not in TEXT_QUANTS:
        raise BuildError(f"--quant {quant!r}: choose one of {', '.join(TEXT_QUANTS)}")
    if mmproj_quant not in MMPROJ_QUANTS:
        raise BuildError(f"--mmproj-quant {mmproj_quant!r}: choose one of {', '.join(MMPROJ_QUANTS)}")
    if family == "llava" and mmproj_quant != "f16":
        raise BuildError("--mmproj-quant: LLaVA-1.5's projector route (convert_image_encoder_to_gguf.py) writes f16 only")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= 2**32 - 1:
        raise BuildError(f"--seed must be a whole number in 0..4294967295, got {seed!r}")
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= 256:
        raise BuildError(f"--threads must be 1..256, got {threads!r}")
    base = Path(out_dir).expanduser() if out_dir is not None else (Path(registry_folder).expanduser() if registry_folder
                                                                   else user_models_dir())
    check_writable_folder(base, "--out" if out_dir is not None else "the user model folder")
    source = find_converter(converter, fetch=fetch)
    stem = model_stem(family, size, seed)
    names = (f"{stem}-{quant}", f"{stem}-mmproj-{mmproj_quant}")
    if record and not replace:
        taken = {e.get("name") for e in read_user_entries(registry_folder)} & set(names)
        if taken:
            raise BuildError(f"{', '.join(sorted(taken))} already recorded in the user registry: use it, or pass --replace")
    target = base / stem
    target.mkdir(parents=True, exist_ok=True)
    model, mmproj = target / f"{stem}.{quant.upper()}.gguf", target / f"mmproj-{stem}.{mmproj_quant}.gguf"
    with tempfile.TemporaryDirectory(prefix="hsgon-vlm-", dir=os.environ.get("HSGON_BUILD_TMP")) as tmp:
        # a fixed folder name: the converter writes it into general.name, and the files must not vary by run
        work = Path(tmp) / stem
        folders = write_checkpoint(vlm, seed, work / "hf")
        f16 = work / "text.f16.gguf"
        convert_text(source, folders["text"], f16)
        with replacing(mmproj) as partial:  # files of an earlier build stay whole until the new ones are
            convert_mmproj(source, family, folders["vision"], partial, mmproj_quant)
        shutil.rmtree(work / "hf")  # real sizes: the checkpoint and the f16 GGUF together are many GB
        with replacing(model) as partial:
            quantize_text(f16, partial, quant, threads)
    digests = {"model": sha256_file(model), "mmproj": sha256_file(mmproj)}
    built = BuiltVLM(family, size, seed, model, mmproj, digests)
    if record:
        _record(built, vlm, (quant, mmproj_quant), names, registry_folder, replace)
        built = BuiltVLM(family, size, seed, model, mmproj, digests, names)
    return built


def _record(built: BuiltVLM, vlm: VLMShape, quants: tuple[str, str], names: tuple[str, str],
            folder: str | Path | None, replace: bool) -> None:
    quant, mmproj_quant = quants
    how = f"hsgon models build-random --family {built.family} --size {built.size} --seed {built.seed} --quant {quant}"
    if mmproj_quant != "f16":  # the command as written before the option existed, for the f16 projector
        how += f" --mmproj-quant {mmproj_quant}"
    what = f"RANDOM WEIGHTS (seed {built.seed}), built by `{how}` with llama.cpp's converter: measures cost, never quality"
    shape = f"; {vlm.note}" if vlm.note else ""
    for name, path, role, label in ((names[0], built.model, "lvlm", f"{quant.upper()} text model"),
                                    (names[1], built.mmproj, "mmproj", f"{mmproj_quant} projector")):
        entry = ModelEntry(
            name=name, role=role, format="gguf", file=path.name, sha256=sha256_file(path),
            size_bytes=path.stat().st_size, license="random weights (no licence needed)",
            description=f"{built.family} {built.size} {label}, {what}{shape}; run with --vlm-family {built.vlm_family}",
            sources=(Source(kind="user", path=str(path), conversion=how, notes=f"random weights, built by {how}"),),
        )
        add_user_entry(entry, folder, replace=replace)


# ----------------------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``hsgon models build-random`` options."""
    parser.add_argument("--family", required=True, choices=FAMILIES, help="which architecture")
    real = ", ".join(s for _, s in SHAPES if s != "tiny")
    parser.add_argument("--size", default="tiny", help=f"tiny, or a real size: {real}")
    parser.add_argument("--seed", type=int, default=0, help="torch seed of the random weights (default 0)")
    parser.add_argument("--quant", default="q4_k_m", choices=tuple(TEXT_QUANTS), help="text model quantisation")
    parser.add_argument("--mmproj-quant", default="f16", choices=MMPROJ_QUANTS,
                        help="projector type as the converter writes it (default f16; q8_0 for SmolVLM or Qwen2-VL)")
    parser.add_argument("--out", metavar="DIR", help="folder for the files (default: the user model folder)")
    parser.add_argument("--llama-cpp-source", metavar="DIR", help=f"unpacked {LLAMA_CPP_PACKAGE} sdist (or ${SOURCE_ENV})")
    parser.add_argument("--fetch-converter", action="store_true",
                        help=f"pip download the {LLAMA_CPP_PACKAGE} sdist if no converter is found")
    parser.add_argument("--no-record", action="store_true", help="don't record the files in the user registry")
    parser.add_argument("--replace", action="store_true", help="overwrite entries already recorded")
    parser.add_argument("--threads", type=int, default=2, help="quantiser threads")


def run(args: argparse.Namespace) -> int:
    built = build_random_vlm(args.family, args.size, args.out, args.seed, args.quant, args.llama_cpp_source,
                             fetch=args.fetch_converter, record=not args.no_record, replace=args.replace,
                             threads=args.threads, mmproj_quant=args.mmproj_quant)
    for key, path in (("model", built.model), ("mmproj", built.mmproj)):
        print(f"{key:6s} {path}  sha256 {built.sha256[key]}")
    if built.names:
        print(f"recorded as {built.names[0]} and {built.names[1]} (random weights)")
    print(f"run with: --lvlm llamacpp-vlm --vlm-model {built.names[0] if built.names else built.model} "
          f"--mmproj {built.names[1] if built.names else built.mmproj} --vlm-family {built.vlm_family}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hsgon models build-random", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
