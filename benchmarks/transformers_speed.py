"""Milliseconds per frame of the torch perception adapters on CPU at 224x224 and 600x600 (median of N frames).

The models are built at their real sizes with random weights (GroundingDINO-tiny: Swin-T + BERT-base; SAM2
Hiera-tiny; SAM ViT-B; BLIP base ITM at 384 px; OpenCLIP ViT-B-32 at 224 px): random weights cost the same
time as trained ones. Each is saved with ``save_pretrained`` (OpenCLIP: its hub folder layout) into a temp
folder and loaded through the adapter, so the timed path is the adapter's own (preprocessing included). The
frames are the three real AI2-THOR frames in ../shared/ithor/frames/ (600x600, and resized to 224x224), cycled.

What is timed, per frame (process CPU time and wall time, median over ``--runs`` frames or fewer, at least 3,
when a row's ``--budget`` of wall seconds runs out: on a machine shared with other jobs CPU time is the figure
that carries over to a quiet robot):
- ``grounding``: ``LangSamSegmenter.ground_image`` for 3 names, with GroundingDINO's own preprocessing (every
  square frame becomes 800x800, so 224² and 600² cost the same) and with the processor set to the frame's own
  size (what a robot can configure in the folder's processor_config.json);
- ``masks``: ``masks_for_boxes`` for 4 boxes (SAM and SAM2 always see 1024 px);
- ``image``: ``encode_images`` for 4 boxes (crops resized to the model's 384 / 224 px);
- ``text``: ``encode`` of 10 short names with an empty cache.

Usage: python benchmarks/transformers_speed.py [--runs 20] [--threads 1] [--budget 90] [--only grounding,masks,image,text]
       [--out benchmarks/reports/transformers_speed.md]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from frames import real_frames
from PIL import Image

from hsgon_local.types import Observation

SIZES = (224, 600)
NAMES = ["countertop", "dining table", "sink"]
TEXTS = ["mug", "kettle", "countertop", "dining table", "refrigerator", "sink basin", "bread", "coffee machine",
         "side table", "alarm clock"]
STAGES = ("grounding", "masks", "image", "text")


def boxes_for(size: int, count: int) -> list[tuple[int, int, int, int]]:
    """A fixed grid of boxes (what a detector would hand over; their content does not change the cost)."""
    step = size // 4
    return [((i % 4) * step, (i // 4) * step, (i % 4) * step + step, (i // 4) * step + step) for i in range(count)]


@dataclass
class Timing:
    runs: int
    wall_ms: float  # median wall time per frame
    cpu_ms: float  # median CPU time of the process per frame (all threads): what a quiet machine's wall time tracks


def measure(run: Callable[[Any], Any], inputs: list[Any], runs: int, budget_s: float) -> Timing:
    """Median over ``runs`` frames, or fewer (at least 3) when the row's wall budget runs out first."""
    run(inputs[0])  # warm-up: first-call allocations and lazy initialisation
    walls, cpus, started = [], [], time.perf_counter()
    for i in range(runs):
        wall, cpu = time.perf_counter(), time.process_time()
        run(inputs[i % len(inputs)])
        walls.append((time.perf_counter() - wall) * 1000.0)
        cpus.append((time.process_time() - cpu) * 1000.0)
        if len(walls) >= 3 and time.perf_counter() - started > budget_s:
            break
    return Timing(len(walls), statistics.median(walls), statistics.median(cpus))


class Rows:
    """Rows of the table, printed as they come (a long run shows progress)."""

    def __init__(self, runs: int, budget_s: float) -> None:
        self.runs, self.budget_s, self.items = runs, budget_s, []  # type: int, float, list[tuple[str, str, Timing]]

    def add(self, what: str, frame: str, run: Callable[[Any], Any], inputs: list[Any]) -> None:
        timing = measure(run, inputs, self.runs, self.budget_s)
        self.items.append((what, frame, timing))
        print(f"{what} | {frame} | n={timing.runs} wall {timing.wall_ms:.0f} ms cpu {timing.cpu_ms:.0f} ms", flush=True)


# ---------------------------------------------------------------- real-size models, random weights


def tokenizer(t: Any) -> Any:
    from hsgon_local.models.registry import load_registry

    # the BERT uncased vocabulary GroundingDINO and BLIP use, from the MiniLM tokenizer package on PyPI
    return t.BertTokenizerFast(tokenizer_file=str(load_registry().get("minilm-l6-v2-tokenizer").resolve()))


def save_grounding_dino(t: Any, folder: Path) -> Path:
    tok = tokenizer(t)
    config = t.GroundingDinoConfig(text_config=t.BertConfig(vocab_size=tok.vocab_size))  # defaults: Swin-T + BERT-base
    t.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    t.GroundingDinoProcessor(image_processor=t.GroundingDinoImageProcessor(), tokenizer=tok).save_pretrained(folder)
    return folder


def save_sam2_tiny(t: Any, folder: Path) -> Path:
    # facebook/sam2-hiera-tiny: Hiera blocks (1, 2, 7, 2), widths 96..768, global attention at blocks 5, 7, 9
    backbone = t.Sam2HieraDetConfig(blocks_per_stage=[1, 2, 7, 2], global_attention_blocks=[5, 7, 9],
                                    window_positional_embedding_background_size=[7, 7])
    t.Sam2Model(t.Sam2Config(vision_config=t.Sam2VisionConfig(backbone_config=backbone))).save_pretrained(folder)
    t.Sam2Processor(image_processor=t.Sam2ImageProcessor()).save_pretrained(folder)
    return folder


def save_sam_vit_b(t: Any, folder: Path) -> Path:
    t.SamModel(t.SamConfig()).save_pretrained(folder)  # SamVisionConfig defaults are ViT-B (768 wide, 12 layers)
    t.SamProcessor(image_processor=t.SamImageProcessor()).save_pretrained(folder)
    return folder


def save_blip(t: Any, folder: Path) -> Path:
    tok = tokenizer(t)
    config = t.BlipConfig(text_config={"vocab_size": tok.vocab_size + 2}, vision_config={"image_size": 384})
    t.BlipForImageTextRetrieval(config).save_pretrained(folder)
    t.BlipProcessor(image_processor=t.BlipImageProcessor(size={"height": 384, "width": 384}),
                    tokenizer=tok).save_pretrained(folder)
    return folder


def save_openclip(folder: Path) -> Path:
    import open_clip
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    model = open_clip.create_model("ViT-B-32", pretrained=None)
    torch.save(model.state_dict(), folder / "open_clip_pytorch_model.bin")
    config = {"model_cfg": open_clip.get_model_config("ViT-B-32"),
              "preprocess_cfg": {"mean": list(open_clip.OPENAI_DATASET_MEAN), "std": list(open_clip.OPENAI_DATASET_STD)}}
    (folder / "open_clip_config.json").write_text(json.dumps(config))
    return folder


# ---------------------------------------------------------------- timing


def time_grounding(t: Any, root: Path, frames: dict[int, list[Observation]], rows: Rows, threads: int) -> None:
    from hsgon_local.adapters.transformers.models import LangSamSegmenter

    langsam = LangSamSegmenter(save_grounding_dino(t, root / "gd"), save_sam2_tiny(t, root / "sam2"), threads=threads)
    images = {size: [Image.fromarray(o.rgb) for o in observations] for size, observations in frames.items()}
    # GroundingDINO's own processor makes every square frame 800x800: 224² and 600² cost the same
    rows.add("GroundingDINO-tiny, 3 names, its processor (800 px short side)", "224² or 600²",
             lambda im: langsam.ground_image(im, NAMES), images[600])
    for size in SIZES:
        langsam._grounding_images = t.GroundingDinoImageProcessor(size={"shortest_edge": size, "longest_edge": size})
        rows.add("GroundingDINO-tiny, 3 names, processor at the frame's size", f"{size}²",
                 lambda im: langsam.ground_image(im, NAMES), images[size])


def time_masks(t: Any, root: Path, frames: dict[int, list[Observation]], rows: Rows, threads: int) -> None:
    from hsgon_local.adapters.transformers.models import LangSamSegmenter

    gd = root / "gd" if (root / "gd").is_dir() else save_grounding_dino(t, root / "gd")
    sam2 = root / "sam2" if (root / "sam2").is_dir() else save_sam2_tiny(t, root / "sam2")
    # SAM and SAM2 always see the frame at 1024 px; the frame size changes only the masks' final upsampling
    for label, folder, sizes in [("SAM2 Hiera-tiny", sam2, SIZES), ("SAM ViT-B", save_sam_vit_b(t, root / "sam"), (600,))]:
        langsam = LangSamSegmenter(gd, folder, threads=threads)
        for size in sizes:
            images, boxes = [Image.fromarray(o.rgb) for o in frames[size]], boxes_for(size, 4)
            rows.add(f"{label} masks, 4 boxes", f"{size}²", lambda im, s=langsam, b=boxes: s.masks_for_boxes(im, b), images)


def time_encoders(t: Any, root: Path, frames: dict[int, list[Observation]], rows: Rows, threads: int,
                  stages: set[str]) -> None:
    from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder, OpenClipTextEncoder
    from hsgon_local.adapters.transformers.models import BlipImageEncoder, BlipTextEncoder, TextCache

    blip, clip = save_blip(t, root / "blip"), save_openclip(root / "clip")
    if "image" in stages:
        encoders = [("BLIP base image encoder (384 px), 4 boxes", BlipImageEncoder(blip, threads)),
                    ("OpenCLIP ViT-B-32 image encoder (224 px), 4 boxes", OpenClipImageEncoder(clip, None, threads))]
        for label, encoder in encoders:
            for size in SIZES:
                boxes = boxes_for(size, 4)
                rows.add(label, f"{size}²", lambda o, e=encoder, b=boxes: e.encode_images(o, b), frames[size])
    if "text" in stages:
        for label, encoder in [("BLIP base text encoder, 10 names", BlipTextEncoder(blip, threads)),
                               ("OpenCLIP ViT-B-32 text encoder, 10 names", OpenClipTextEncoder(clip, None, threads))]:
            def fresh(_: Any, e: Any = encoder) -> Any:
                e._cache = TextCache()  # every run pays for the model, as a new name would
                return e.encode(TEXTS)

            rows.add(label, "-", fresh, [None])


def report(rows: Rows, threads: int, load: tuple[float, float], seconds: float) -> str:
    lines = [
        "# Torch perception adapters: ms per frame on CPU",
        "",
        f"Command: `python benchmarks/transformers_speed.py --runs {rows.runs} --threads {threads} --budget "
        f"{rows.budget_s:.0f}`: per row the median over up to {rows.runs} frames (the three real AI2-THOR frames, "
        f"cycled; fewer, at least 3, where the row's {rows.budget_s:.0f} s budget ran out: column n) after one "
        f"warm-up; torch {threads} thread(s); {platform.machine()}, {os.cpu_count()} cores; load average "
        f"{load[0]:.1f} at the start and {load[1]:.1f} at the end; {seconds:.0f} s in all.",
        "Models at their real sizes with random weights (trained weights cost the same). **cpu ms** is the process's",
        "CPU time per frame: on a machine shared with other jobs it is what a quiet machine's wall time at this",
        "thread count tracks; **wall ms** is what this busy machine gave.",
        "",
        "| what | frame | n | cpu ms | wall ms |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {what} | {frame} | {t.runs} | {t.cpu_ms:,.0f} | {t.wall_ms:,.0f} |" for what, frame, t in rows.items]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--budget", type=float, default=90.0, help="wall seconds per row before it stops at 3+ frames")
    parser.add_argument("--only", default=",".join(STAGES), help=f"comma-separated stages from {', '.join(STAGES)}")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    import torch
    import transformers as t

    torch.manual_seed(0)
    stages = set(args.only.split(","))
    frames = {size: real_frames(size) for size in SIZES}
    load_start, started = os.getloadavg()[0], time.perf_counter()
    rows = Rows(args.runs, args.budget)
    with tempfile.TemporaryDirectory(prefix="hsgon-torch-speed-") as tmp:
        root = Path(tmp)
        if "grounding" in stages:
            time_grounding(t, root, frames, rows, args.threads)
        if "masks" in stages:
            time_masks(t, root, frames, rows, args.threads)
        if stages & {"image", "text"}:
            time_encoders(t, root, frames, rows, args.threads, stages)
    text = report(rows, args.threads, (load_start, os.getloadavg()[0]), time.perf_counter() - started)
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
