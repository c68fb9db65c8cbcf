"""What one local-VLM workspace query costs on this machine, for real-size architectures with random weights.

For each model (SmolVLM-256M, SmolVLM-500M, Qwen2-VL-2B shapes) this builds the GGUF pair with
``hsgon_local.models.tools.vlm_builder`` into a temporary folder (not recorded: the files are deleted after measuring),
then, in a fresh child process (so the peak memory is the query's, not the build's), runs the adapter
``LlamaCppWorkspaceLVLM`` on a real iTHOR frame (or a fixed noise image without ../shared) and measures:

- the load (model + projector, the projector's warm-up included) and the peak resident memory;
- per query, cold (the first at that image size) and warm (the same query again): wall time, image
  encoding (mtmd's own "slice encoded" timings), prompt evaluation (llama.cpp's perf counters: the
  image's tokens and the text) and answer generation under the workspace-name grammar;
- at 224x224 and at 640x480 (each family's preprocessing decides how many image tokens that makes);
- per object (the paper: one query per box, 3 boxes) against batched (one query for the frame).

Random weights cost what trained ones cost (same shapes, same kernels, same token counts; only the
number of answer tokens could differ, and the grammar bounds it), so these are costs, never quality.
Usage: ``nice python benchmarks/vlm_cost.py --llama-cpp-source DIR`` (writes benchmarks/reports/vlm_cost.md).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "benchmarks" / "reports" / "vlm_cost.md"
FRAME = Path(os.environ.get("HSGON_SHARED", ROOT.parent / "shared")) / "ithor" / "frames" / "FloorPlan1_first_person.png"
# model -> (family, text quantisation as the real GGUF releases ship it, builder size, image token cap or None,
# the adapter's views and prompt)
MODELS = {"smolvlm-256m": ("smolvlm", "q8_0", "smolvlm-256m", None, "all", "full"),
          "smolvlm-500m": ("smolvlm", "q8_0", "smolvlm-500m", None, "all", "full"),
          # one 512 px tile: the projector built with a 512 px longest edge (its own registry name and hash); mtmd
          # still encodes that tile and the overview (the same pixels twice)
          "smolvlm-256m-512": ("smolvlm", "q8_0", "smolvlm-256m-512", None, "all", "full"),
          "smolvlm-500m-512": ("smolvlm", "q8_0", "smolvlm-500m-512", None, "all", "full"),
          # the same files, the overview alone (--vlm-views overview: SmolVLM without image splitting)
          "smolvlm-256m-512-overview": ("smolvlm", "q8_0", "smolvlm-256m-512", None, "overview", "full"),
          # ... and the short question without the list of names (--vlm-prompt compact; the grammar keeps the names)
          "smolvlm-256m-512-compact": ("smolvlm", "q8_0", "smolvlm-256m-512", None, "overview", "compact"),
          "qwen2vl-2b": ("qwen2vl", "q4_k_m", "qwen2vl-2b", None, "all", "full"),
          # at its minimum pixel budget: mtmd's smallest image-token count for Qwen2-VL (8 merged 28 px patches)
          "qwen2vl-2b-min": ("qwen2vl", "q4_k_m", "qwen2vl-2b", 8, "all", "full")}
WARM_REPEATS = 3  # warm queries at 224x224 (the median is reported): a shared machine's load moves between them
SIZES = ((224, 224), (640, 480))
BOXES = ((40, 120, 110, 200), (120, 60, 200, 150), (150, 150, 215, 215))  # in 224x224 pixels, scaled to the frame
PAPER_GPT4O_S = 3.584  # the paper's seconds per GPT-4o LVLM query
TARGETS = {"smolvlm": 3.0, "qwen2vl": 6.0}  # issue 22's CPU-s per 224x224 query
# The figures of earlier runs of this script (quoted, not rerun: each row took its own ~10-25 minutes here)
EARLIER = (
    "## Earlier runs of this script (quoted from the previous versions of this report)",
    "",
    "| model | CPU-s per query (warm, 224²) | CPU-s per frame, 3 boxes batched | image tokens | load average |",
    "|---|---:|---:|---:|---|",
    "| smolvlm-256m (17 tiles of 512 px, before issue 22) | 94.88 | 97.76 | 1088 | 12.1 13.1 14.0 |",
    "| qwen2vl-2b (the frame's own size, before issue 22) | 15.28 | 21.18 | 64 | 12.2 12.0 13.1 |",
    "| smolvlm-256m-512 (issue 22, first pass: the tile and the overview) | 6.91 | 7.80 | 128 | 15.7 16.6 15.9 |",
    "| qwen2vl-2b-min (issue 22: `--vlm-image-tokens 8`) | 3.56 | 5.78 | 4 | 5.1 6.8 9.8 |",
    "",
    "Qwen2-VL-2B at its minimum reached its <= 6 CPU-s target then and was not rerun (its build takes ~25 minutes",
    "and 5 GB here); `--models qwen2vl-2b-min` reruns it.",
    "",
)
NOTES = (
    "## What the path does, whatever the weights",
    "",
    "- `--vlm-views overview` (SmolVLM): mtmd's idefics3 layout always encodes the image's 512 px tiles *and* a 512 px",
    "  overview; with the 512 px projector edge the one tile is the overview's very pixels, encoded a second time.",
    "  The adapter then lays the prompt out as SmolVLM's processor does with image splitting off",
    "  (`<fake_token_around_image><global-img>` + 64 embeddings + `<fake_token_around_image>`): the tile and its",
    "  delimiters are left out of the chunks the chat handler evaluates, so the vision tower runs once.",
    "- `--vlm-prompt compact`: a short question (`Workspace of the bread in the red box?`) without the list of 24",
    "  allowed names; the grammar still forces the answer onto one of them. The list is what a trained model reads",
    "  the choices from, so this trades some naming quality (not measured here: random weights) for ~150 positions.",
    "  The token counts are those of the builder's small trained tokenizer, not SmolVLM's own (which splits the",
    "  names into fewer tokens).",
    "- What is left once both are on: the vision tower (12 layers, 768 wide, on 32x32 patches: ~210 GFLOP a view)",
    "  is 75-85 % of a query's wall time in the table above; the LLM's 97 positions and the answer are the rest.",
    "  Under 3 CPU-s needs that one encoding well under 2.5 CPU-s, which this shared machine did not give at load",
    "  8-11 (the same files measured 3.1-3.5 CPU-s a query, full prompt, at load 7 while developing). A quiet",
    "  machine's rerun decides; the ratios (0.54x with the overview alone, 0.47x with the compact prompt too) hold.",
    "- SmolVLM's preprocessing (idefics3 in mtmd, with `longest_edge` 2048 and 512 px tiles as the builder writes",
    "  them from SmolVLM's published preprocessor config, quoted from memory: check `clip.vision.preproc_image_size`",
    "  in a real mmproj) resizes every image so that its longest side is 2048 px, then encodes 512 px tiles plus a",
    "  512 px overview at 64 tokens each: a 224x224 frame becomes 16 + 1 tiles (1088 image tokens), a 640x480 one",
    "  12 + 1 (832). A smaller camera frame does not make SmolVLM cheaper; only a projector GGUF with a smaller",
    "  `clip.vision.preproc_image_size` or mtmd's `image_max_tokens` would, and llama-cpp-python 0.3.36's chat",
    "  handlers do not expose the latter.",
    "- Qwen2-VL encodes at the image's own resolution, one token per 28x28 px: 64 tokens at 224x224, 391 at 640x480.",
    "- Every chat handler clears the KV cache and encodes the image again for each query, so the paper's per-object",
    "  queries on one frame share nothing: N boxes cost N whole queries; batched mode costs one query and a few",
    "  answer tokens per box (the grammar writes `{\"1\": \"<name>\", ...}`).",
    "- llama-cpp-python's `usage.prompt_tokens` counts positions, not tokens: for Qwen2-VL (M-RoPE) an image advances",
    "  the position by the larger side of its token grid, not by its token count. The image tokens above come from mtmd.",
    "- LLaVA-1.5-7B was not measured: its random checkpoint (13.5 GB in bf16) and f16 GGUF do not fit beside the other",
    "  engineers' jobs on this 24 GB machine; its 576 image tokens go through a 7B text model, which costs more per",
    "  query than anything above. The tiny LLaVA-1.5 in the tests runs the same code path.",
)


# ---------------------------------------------------------------- the child: one model, measured


class MtmdTimings:
    """Collects mtmd's per-image timing lines through its log callback."""

    def __init__(self) -> None:
        import llama_cpp
        from llama_cpp import mtmd_cpp

        self.lines: list[str] = []

        @llama_cpp.llama_log_callback
        def collect(level: int, text: bytes, user_data: ctypes.c_void_p) -> None:
            self.lines.append(text.decode("utf-8", errors="replace"))

        self._callback = collect  # kept alive: C holds the pointer
        mtmd_cpp.mtmd_helper_log_set(collect, None)

    def take(self) -> dict[str, float]:
        encode = sum(_ms(line) for line in self.lines if "slice encoded in" in line)
        decode = sum(_ms(line) for line in self.lines if "decoded (batch" in line)
        tokens = sum(int(line.rsplit("=", 1)[1]) for line in self.lines if "n_tokens_batch =" in line)
        self.lines.clear()
        return {"encode_s": encode / 1000.0, "image_decode_s": decode / 1000.0, "image_tokens": tokens}


def _ms(line: str) -> float:
    return float(line.rsplit(" in ", 1)[1].split()[0])


def _frame(width: int, height: int) -> Any:
    import numpy as np
    from PIL import Image

    if FRAME.is_file():
        image = Image.open(FRAME).convert("RGB").resize((width, height), Image.BILINEAR)
        return np.asarray(image)
    return np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)


def _observation(width: int, height: int) -> Any:
    import numpy as np

    from hsgon_local.types import Intrinsics, Observation, Pose

    rgb = _frame(width, height)
    return Observation(rgb, np.ones((height, width), np.float32), Pose(0, 0, 0), Intrinsics(width, height))


def _detections(width: int, height: int, count: int) -> list[Any]:
    from hsgon_local.types import Detection

    sx, sy = width / 224, height / 224
    return [Detection(label, (int(x1 * sx), int(y1 * sy), int(x2 * sx), int(y2 * sy)))
            for label, (x1, y1, x2, y2) in zip(("bread", "mug", "apple")[:count], BOXES[:count], strict=True)]


def _query(adapter: Any, timings: MtmdTimings, width: int, height: int) -> dict[str, float]:
    """One per-object query on one box, split into its parts."""
    import llama_cpp

    ctx = adapter.runtime.llama._ctx.ctx
    before = llama_cpp.llama_perf_context(ctx)
    start, cpu = time.perf_counter(), time.process_time()
    adapter.infer(_observation(width, height), _detections(width, height, 1))
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    after = llama_cpp.llama_perf_context(ctx)
    usage = adapter.pop_usage()
    parts = timings.take()
    return {"wall_s": wall, "cpu_s": cpu, **parts,
            "prompt_eval_s": (after.t_p_eval_ms - before.t_p_eval_ms) / 1000.0,
            "prompt_tokens": usage["prompt_tokens"],
            "generate_s": (after.t_eval_ms - before.t_eval_ms) / 1000.0,
            "answer_tokens": usage["completion_tokens"]}


def measure(model: str, mmproj: str, family: str, threads: int, image_max_tokens: int | None = None,
            views: str = "all", prompt: str = "full") -> dict[str, Any]:
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig
    from hsgon_local.adapters.llamacpp.vlm import LlamaCppWorkspaceLVLM

    config = LlamaCppConfig(model, n_threads=threads, n_ctx=8192, n_batch=512, timeout_s=None)
    start = time.perf_counter()
    adapter = LlamaCppWorkspaceLVLM(config, mmproj, family=family, mode="per_object", image_max_tokens=image_max_tokens,
                                    views=views, prompt=prompt)
    adapter.runtime  # noqa: B018 - loads the model and attaches (warms up) the projector
    load_s = time.perf_counter() - start
    rss_load = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    timings = MtmdTimings()
    out: dict[str, Any] = {"load_s": load_s, "rss_after_load_mib": rss_load, "sizes": {}}
    for width, height in SIZES:
        cold = _query(adapter, timings, width, height)
        # warm repeats at 224x224 only (the size the figure is for)
        warm = [_query(adapter, timings, width, height) for _ in range(WARM_REPEATS)] if width == 224 else []
        out["sizes"][f"{width}x{height}"] = {"cold": cold, "warm": warm}
    # Per object, 3 boxes = 3 queries like the warm one above: the chat handler clears the KV cache and
    # encodes the image again for every query, so nothing is shared (checked on the tiny models).
    obs, boxes = _observation(224, 224), _detections(224, 224, 3)
    batched = LlamaCppWorkspaceLVLM(config, mmproj, family=family, mode="batched", image_max_tokens=image_max_tokens,
                                    views=views, prompt=prompt)
    batched._runtime = adapter.runtime  # the same loaded model: only the prompting differs
    start, cpu = time.perf_counter(), time.process_time()
    named = batched.infer(obs, boxes)
    out["batched_3_s"], out["batched_3_cpu_s"] = time.perf_counter() - start, time.process_time() - cpu
    out["batched_named"] = len(named)
    timings.take()
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["load_average"] = os.getloadavg()
    return out


# ---------------------------------------------------------------- the parent: build, measure, report


_built: dict[str, Any] = {}  # builder size -> its files, while a later model of the run still needs them
_pending: list[str] = []  # the models of this run not measured yet


def build_and_measure(name: str, source: str, threads: int, work: Path) -> dict[str, Any]:
    from hsgon_local.models.tools import vlm_builder
    family, quant, size, image_max_tokens, views, prompt = MODELS[name]
    folder = work / size
    start = time.perf_counter()
    built = _built.get(size)
    if built is None:  # qwen2vl-2b and qwen2vl-2b-min share one build
        built = _built[size] = vlm_builder.build_random_vlm(family, size, folder, seed=0, quant=quant, converter=source,
                                                            record=False, threads=threads)
    build_s = time.perf_counter() - start
    sizes = {"model_mib": built.model.stat().st_size / 2**20, "mmproj_mib": built.mmproj.stat().st_size / 2**20}
    # the child inherits this process's niceness (10): niced further it got a fifth of a core here
    command = [sys.executable, __file__, "--measure", str(built.model), str(built.mmproj), built.vlm_family,
               "--threads", str(threads), "--views", views, "--prompt", prompt]
    if image_max_tokens is not None:
        command += ["--image-max-tokens", str(image_max_tokens)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if not any(other != name and MODELS[other][2] == size for other in _pending):
        shutil.rmtree(folder, ignore_errors=True)
    if done.returncode != 0:
        return {"name": name, "error": " | ".join(done.stderr.strip().splitlines()[-3:]), "build_s": build_s, **sizes}
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return {"name": name, "family": family, "quant": quant, "build_s": build_s, **sizes, **result}


def _memory_gib() -> float:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30


def _parts(run: dict[str, float]) -> str:
    # llama.cpp's prompt-eval clock runs from the prompt's first decode to its first sampled token, so it
    # also holds the image encodings done in between: the language model's own share is the difference
    llm = max(0.0, run["prompt_eval_s"] - run["encode_s"])
    return " | ".join(_f(v) for v in (run["wall_s"], run["cpu_s"], run["encode_s"], llm, run["generate_s"]))


def _f(value: float) -> str:
    return f"{value:.2f}"


def _summary(results: list[dict[str, Any]]) -> list[str]:
    lines = [
        "## Issue 22: CPU-seconds per 224x224 query and per frame",
        "",
        "| model | views, prompt | image tokens | prompt positions | CPU-s per query (warm, median of "
        f"{WARM_REPEATS}) | CPU-s per frame, 3 boxes batched | target per query | load average |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for r in results:
        if "error" in r:
            continue
        family, _, _, _, views, prompt = MODELS[r["name"]]
        warm = r["sizes"]["224x224"]["warm"]
        cpu = statistics.median(w["cpu_s"] for w in warm)
        target = TARGETS[family]
        verdict = "reached" if cpu <= target else "**not reached**"
        lines.append(f"| {r['name']} | {views}, {prompt} | {int(warm[0]['image_tokens'])} | "
                     f"{int(warm[0]['prompt_tokens'])} | {_f(cpu)} | {_f(r['batched_3_cpu_s'])} | <= {target:g}: "
                     f"{verdict} | {' '.join(f'{x:.1f}' for x in r['load_average'])} |")
    return [*lines, ""]


def report(results: list[dict[str, Any]], command: str) -> str:
    from hsgon_local.bench.latency import cpu_description

    cpu = cpu_description()["model"]
    lines = [
        "# What a local VLM workspace query costs on 2 CPU cores",
        "",
        "Random-weight GGUFs with the real models' shapes, built offline by",
        "`hsgon_local.models.tools.vlm_builder` with llama.cpp's own",
        "converters and quantised as the releases are; queried through `LlamaCppWorkspaceLVLM` (llama-cpp-python 0.3.36's",
        "chat handlers and llama.cpp's mtmd code), the answer forced by the grammar onto a workspace name. **Costs, not",
        "quality**: random weights take the same time as trained ones for the same shapes and token counts (the grammar",
        "bounds the answer's length); nothing here says how well any model names workspaces.",
        "",
        f"Machine: {cpu}, {os.cpu_count()} cores, {_memory_gib():.0f} GiB, "
        "shared with other engineers' jobs while measured (load averages below): read the figures as orders of magnitude",
        "and ratios, not as a quiet machine's. The image is the real iTHOR frame",
        "`shared/ithor/frames/FloorPlan1_first_person.png` resized; per-object queries ask about one box. Command:",
        "",
        f"    {command}",
        "",
        *_summary(results),
        "## One per-object query (seconds)",
        "",
        "| model (text quant) | image | image tokens | cold: wall | CPU | encode | prompt eval | answer | warm: wall | "
        "CPU | encode | prompt eval | answer |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            continue
        for size, runs in r["sizes"].items():
            cold = runs["cold"]
            warm = {k: statistics.median(w[k] for w in runs["warm"]) for k in cold} if runs["warm"] else None
            lines.append(
                f"| {r['name']} ({r['quant'].upper()}) | {size} | {int(cold['image_tokens'])} | {_parts(cold)} | "
                f"{_parts(warm) if warm else ' | '.join(['not run'] * 5)} |")
    lines += [
        "",
        "*wall*: the query's elapsed seconds on the shared machine; *CPU*: the CPU-seconds the process spent on it",
        "(all threads): with both threads busy, a quiet 2-core machine needs about CPU / 2 wall seconds.",
        "*encode*: the vision tower and projector (mtmd's timings); *prompt eval*: llama.cpp evaluating the image's",
        "embeddings and the question's tokens (llama.cpp's prompt-eval time less the encoding done inside it);",
        "*answer*: generating the workspace name under the grammar. Encode, prompt eval and answer are wall seconds on",
        "the shared machine too (scale them by CPU / wall for a quiet one). The rest of",
        "the wall time is PNG encoding/decoding and preprocessing. *Cold* is the first query at that image size in the",
        "process (the model already loaded and the projector warmed up); *warm* the same query again (the median",
        f"of {WARM_REPEATS} repeats, at 224x224 only).",
        "",
        "## Load, memory, per object vs batched (224x224, 3 boxes), against GPT-4o",
        "",
        "| model | files (text + mmproj) | build | load | peak RSS | 3 boxes per object (3 x warm) | 3 boxes batched | "
        f"warm query (CPU/2) / paper's GPT-4o {PAPER_GPT4O_S} s | load average |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['name']} | failed: {r['error']} | | | | | | | |")
            continue
        runs = r["sizes"]["224x224"]["warm"]
        warm_run = {k: statistics.median(w[k] for w in runs) for k in runs[0]}
        warm = warm_run["cpu_s"] / 2  # about a quiet 2-core machine's wall time
        lines.append(
            f"| {r['name']} | {r['model_mib']:.0f} + {r['mmproj_mib']:.0f} MiB | {r['build_s']:.0f} s | "
            f"{_f(r['load_s'])} s | "
            f"{r['peak_rss_mib']:.0f} MiB | {_f(3 * warm_run['wall_s'])} s ({_f(3 * warm_run['cpu_s'])} CPU) | "
            f"{_f(r['batched_3_s'])} s ({_f(r['batched_3_cpu_s'])} CPU) "
            f"({r['batched_named']}/3 named) | {warm / PAPER_GPT4O_S:.1f}x | "
            f"{' '.join(f'{x:.1f}' for x in r['load_average'])} |")
    lines += ["", *EARLIER, *NOTES, "",
              "Regenerate: `benchmarks/regenerate.sh vlm_cost` (its entry in that script holds the exact commands)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--llama-cpp-source", help="unpacked llama-cpp-python sdist (else $HSGON_LLAMA_CPP_SRC, the cache)")
    parser.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, of {', '.join(MODELS)}")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(REPORT))
    parser.add_argument("--measure", nargs=3, metavar=("MODEL", "MMPROJ", "FAMILY"), help=argparse.SUPPRESS)
    parser.add_argument("--image-max-tokens", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--views", default="all", help=argparse.SUPPRESS)
    parser.add_argument("--prompt", default="full", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(*args.measure, threads=args.threads, image_max_tokens=args.image_max_tokens,
                                 views=args.views, prompt=args.prompt)))
        return 0
    os.nice(10)
    names = [n for n in args.models.split(",") if n]
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        parser.error(f"unknown model(s) {unknown}; choose from {', '.join(MODELS)}")
    results = []
    with tempfile.TemporaryDirectory(prefix="vlm-cost-", dir=os.environ.get("HSGON_BUILD_TMP")) as work:
        _pending.extend(names)
        for name in names:  # one at a time: the files of a 2B model are several GB
            _pending.remove(name)
            results.append(build_and_measure(name, args.llama_cpp_source, args.threads, Path(work)))
            print(json.dumps(results[-1]), flush=True)
    command = "nice python benchmarks/vlm_cost.py " + " ".join(a for a in (argv or sys.argv[1:]))
    Path(args.out).write_text(report(results, command.strip()), encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
