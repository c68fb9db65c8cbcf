"""The widest llama.cpp CPU build that works on this machine, from the text of /proc/cpuinfo.

llama.cpp's default ``-march=native`` build turns on AMX on Sapphire Rapids class CPUs, and its AMX
kernels crash at the first decode there; the project's portable flags (AVX2) work everywhere but
leave AVX-512 unused. This module reads the CPU's flags and returns CMake arguments that enable
AVX-512 (with VNNI, VBMI and BF16 where present) when the CPU has AVX-512 F/BW/VL, the portable
AVX2 set otherwise, and AMX never. It also records the choice beside the virtualenv so
``hsgon models doctor`` can say which build is installed.

It reads text and writes one small JSON file; it never runs a compiler or pip (install.sh does).

    python -m hsgon_local.models.tools.cpu_features --cmake-args           # what install.sh passes as CMAKE_ARGS
    python -m hsgon_local.models.tools.cpu_features --smoke-test           # exit 1 when the installed build can't decode
    python -m hsgon_local.models.tools.cpu_features --record VENV          # also write VENV/hsgon-llama-build.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from hsgon_local.types.files import write_atomic

CPUINFO = Path("/proc/cpuinfo")
RECORD_FILE = "hsgon-llama-build.json"
RECORD_SCHEMA = "hsgon-llama-build/1"

# Always off: AMX kernels crash here (see docs/ENVIRONMENT), and a native build would pick them up.
ALWAYS_OFF = ("GGML_NATIVE", "GGML_AMX_TILE", "GGML_AMX_INT8", "GGML_AMX_BF16")
# The portable build the project has always shipped: x86-64-v3 (Haswell and later).
PORTABLE_ON = ("GGML_AVX", "GGML_AVX2", "GGML_FMA", "GGML_F16C", "GGML_BMI2")
PORTABLE_NEEDS = ("avx", "avx2", "fma", "f16c", "bmi2")
# AVX-512 is used only when the subsets ggml's AVX-512 kernels are compiled for are all there.
AVX512_NEEDS = ("avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512cd")
AVX512_EXTRAS = {"GGML_AVX512_VNNI": "avx512_vnni", "GGML_AVX512_VBMI": "avx512vbmi", "GGML_AVX512_BF16": "avx512_bf16"}


@dataclass(frozen=True)
class BuildChoice:
    """The chosen llama.cpp CPU build: a name, its CMake options, and why."""

    build: str  # "avx512", "avx2" (portable) or "generic" (no AVX2: llama.cpp's baseline)
    options: dict[str, bool]
    reason: str

    def _replace_reason(self, reason: str) -> BuildChoice:
        return BuildChoice(self.build, self.options, reason)

    @property
    def cmake_args(self) -> str:
        return " ".join(f"-D{name}={'ON' if on else 'OFF'}" for name, on in self.options.items())


def parse_flags(cpuinfo_text: str) -> frozenset[str]:
    """The CPU flags of the first processor listed (x86 ``flags``; other architectures give none)."""
    for line in cpuinfo_text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "flags":
            return frozenset(value.split())
    return frozenset()


def _has(flags: Iterable[str], needed: Sequence[str]) -> bool:
    have = set(flags)
    return all(flag in have for flag in needed)


def choose_build(flags: Iterable[str]) -> BuildChoice:
    """The widest build the flags allow (AMX always off)."""
    flags = frozenset(flags)
    options = dict.fromkeys(ALWAYS_OFF, False)
    if not _has(flags, PORTABLE_NEEDS):
        missing = [f for f in PORTABLE_NEEDS if f not in flags]
        options.update(dict.fromkeys(PORTABLE_ON, False))
        options.update(dict.fromkeys(("GGML_AVX512", *AVX512_EXTRAS), False))
        return BuildChoice("generic", options, f"no {', '.join(missing)}: llama.cpp's baseline kernels")
    options.update(dict.fromkeys(PORTABLE_ON, True))
    if not _has(flags, AVX512_NEEDS):
        options.update(dict.fromkeys(("GGML_AVX512", *AVX512_EXTRAS), False))
        return BuildChoice("avx2", options, "no AVX-512 F/BW/VL/DQ/CD: the portable AVX2 build")
    options["GGML_AVX512"] = True
    extras = {name: flag in flags for name, flag in AVX512_EXTRAS.items()}
    options.update(extras)
    options["GGML_AVX_VNNI"] = "avx_vnni" in flags
    on = ", ".join(["AVX-512", *(name.removeprefix("GGML_AVX512_") for name, on in extras.items() if on)])
    amx = " (AMX present, kept off: its kernels crash)" if any(f.startswith("amx") for f in flags) else ""
    return BuildChoice("avx512", options, f"{on}{amx}")


def detect(cpuinfo: Path = CPUINFO) -> BuildChoice:
    """The choice for this machine; a machine without /proc/cpuinfo (or not x86) gets the baseline."""
    machine = platform.machine().lower()
    if machine not in ("x86_64", "amd64"):
        return BuildChoice("default", {}, f"not x86-64 ({machine}): llama.cpp's own defaults (AMX is x86 only)")
    if not cpuinfo.is_file():
        return choose_build(PORTABLE_NEEDS)._replace_reason(f"{cpuinfo} unreadable: the portable AVX2 build")
    return choose_build(parse_flags(cpuinfo.read_text(errors="replace")))


def record(venv: Path, choice: BuildChoice) -> Path:
    """Write the choice to ``VENV/hsgon-llama-build.json`` (what ``hsgon models doctor`` prints)."""
    path = Path(venv) / RECORD_FILE
    data = {"schema": RECORD_SCHEMA, **asdict(choice), "cmake_args": choice.cmake_args, "machine": platform.machine()}
    write_atomic(path, json.dumps(data, indent=1) + "\n")
    return path


def read_record(venv: Path | None = None) -> dict | None:
    """The recorded build of a virtualenv (default: the running one), or None when none was recorded."""
    path = Path(venv or sys.prefix) / RECORD_FILE
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("schema") == RECORD_SCHEMA else None


# Decodes a few tokens with the installed llama-cpp-python, in a child process: a build with a bad
# kernel (the AMX crash) dies with a signal at the first decode, which must not take the caller with it.
_SMOKE = """
import sys
import llama_cpp
llama = llama_cpp.Llama(model_path=sys.argv[1], n_ctx=256, n_threads=2, n_threads_batch=2, verbose=False)
out = llama.create_completion("The kitchen has a", max_tokens=4, temperature=0.0)
assert out["choices"][0]["text"] is not None
print("decoded", out["usage"]["completion_tokens"], "tokens")
"""


def smoke_test(model_path: str | Path | None = None, timeout_s: float = 300.0) -> tuple[bool | None, str]:
    """(ok, detail): does the installed llama.cpp decode with a real GGUF? ``None`` when there is no
    model to try (SmolLM2 from the registry unless a path is given)."""
    if model_path is None:
        from hsgon_local.models.registry import ModelError, load_registry

        try:
            model_path = load_registry().get("smollm2-135m-instruct-q4_1").resolve()
        except ModelError as exc:
            return None, f"no model to decode with ({exc})"
    try:
        done = subprocess.run([sys.executable, "-c", _SMOKE, str(model_path)], capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return False, f"no decode within {timeout_s:g} s"
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or [f"exit status {done.returncode}"])[-1]
        return False, f"decode failed (exit status {done.returncode}): {last}"
    return True, done.stdout.strip()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hsgon_local.models.tools.cpu_features",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--cmake-args", action="store_true", help="print the CMAKE_ARGS for llama-cpp-python")
    parser.add_argument("--record", type=Path, metavar="VENV", help=f"write VENV/{RECORD_FILE}")
    parser.add_argument("--cpuinfo", type=Path, default=CPUINFO, help="read this file instead of /proc/cpuinfo")
    parser.add_argument("--portable", action="store_true", help="choose the portable AVX2 build whatever the CPU has")
    parser.add_argument("--smoke-test", action="store_true",
                        help="decode a few tokens with the installed llama-cpp-python (exit 1 when it fails)")
    args = parser.parse_args(argv)
    if args.smoke_test:
        ok, detail = smoke_test()
        print(f"llama.cpp smoke test: {'ok' if ok else 'skipped' if ok is None else 'FAILED'}: {detail}",
              file=sys.stderr if ok is False else sys.stdout)
        return 1 if ok is False else 0
    choice = detect(args.cpuinfo)
    if args.portable and choice.build == "avx512":
        choice = choose_build(PORTABLE_NEEDS)
    if args.record:
        if not args.record.is_dir():
            print(f"--record: {args.record} is not a folder (give the virtualenv's path)", file=sys.stderr)
            return 2
        record(args.record, choice)
    if args.cmake_args:
        print(choice.cmake_args)
    else:
        print(f"{choice.build}: {choice.reason}\n{choice.cmake_args}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
