"""int8 CenterNet variants against the float model: onnxruntime's static quantisation with each of its main
choices (calibration method, format, weights, which operators), calibrated on the offline world's views
(``envs.calibration``), measured on the 3 real iTHOR frames (224² and 600²) and on 40 held-out offline-world
views (``perception_speed.held_out_views``): float detections found again (same label, IoU >= 0.5) and CPU ms a
frame (1 thread, median). Writes benchmarks/reports/int8_variants.md.

Usage: python benchmarks/int8_variants.py [--runs 20] [--out benchmarks/reports/int8_variants.md]
(about 15 minutes on 2 busy cores; the Percentile and Entropy calibrators take up to 14 GB of memory)
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from frames import ROOT, SHARED, real_frames, write_report
from hsgon_local.adapters.onnx.detectors import CenterNetDetector
from perception_speed import SIZES, held_out_views, matched

from hsgon_local.envs.calibration import calibration_frames
from hsgon_local.models.tools.quantize_onnx import QuantizationChoices, quantize_model
from hsgon_local.types import Observation

FLOAT = SHARED / "models" / "detectors" / "centernet_coco80.onnx"
VARIANTS: dict[str, QuantizationChoices] = {
    "QDQ, per-channel, MinMax (`models quantize --type int8`)": QuantizationChoices(),
    "Percentile (99.999 %) calibration": QuantizationChoices(method="Percentile"),
    "Entropy calibration": QuantizationChoices(method="Entropy"),
    "7-bit weights (reduce_range)": QuantizationChoices(reduce_range=True),
    "uint8 weights (u8u8)": QuantizationChoices(weight_type="QUInt8"),
    "only the convolutions quantised": QuantizationChoices(op_types=("Conv",)),
    "QOperator format": QuantizationChoices(quant_format="QOperator"),
}


def cpu_ms(detector: CenterNetDetector, frames: list[Observation], runs: int) -> float:
    detector.detect(frames[0])
    times = []
    for k in range(runs):
        start = time.process_time()
        detector.detect(frames[k % len(frames)])
        times.append((time.process_time() - start) * 1000.0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports" / "int8_variants.md")
    args = parser.parse_args(argv)
    floating = CenterNetDetector(FLOAT, threads=1)
    frame_sets = {f"real {size}²": real_frames(size) for size in SIZES}
    frame_sets["held-out views"] = held_out_views()
    reference = {name: [floating.detect(f) for f in frames] for name, frames in frame_sets.items()}
    calibration = [floating.tensor(frame) for frame in calibration_frames()]
    load_before = os.getloadavg()[0]
    header = ["| variant | " + " | ".join(f"{name}: matched / float ({len(frame_sets[name])} frames)" for name in frame_sets)
              + " | CPU ms a frame (1 thread) |", "|---|" + "---:|" * (len(frame_sets) + 1)]
    rows = ["| float model | " + " | ".join(f"{sum(map(len, r))} / {sum(map(len, r))}" for r in reference.values())
            + f" | {cpu_ms(floating, frame_sets['held-out views'], args.runs):.1f} |"]
    print(*header, rows[0], sep="\n", flush=True)
    with tempfile.TemporaryDirectory(prefix="hsgon-int8-") as tmp:
        for label, choices in VARIANTS.items():
            path = Path(tmp) / "variant.onnx"
            quantize_model(FLOAT, path, floating.input_name, calibration, choices)
            variant = CenterNetDetector(path, threads=1)
            cells = []
            for name, frames in frame_sets.items():
                found = sum(matched(r, variant.detect(f)) for r, f in zip(reference[name], frames, strict=True))
                cells.append(f"{found} / {sum(map(len, reference[name]))}")
            speed = cpu_ms(variant, frame_sets["held-out views"], args.runs)
            rows.append(f"| {label} | " + " | ".join(cells) + f" | {speed:.1f} |")
            print(rows[-1], flush=True)
    load = (load_before + os.getloadavg()[0]) / 2
    report = [
        "# int8 CenterNet variants against the float model",
        "",
        f"Command: `python benchmarks/int8_variants.py --runs {args.runs}` on {platform.machine()}, {os.cpu_count()} cores "
        f"shared with other work, {time.strftime('%Y-%m-%d', time.gmtime())}, 1-minute load average {load:.1f}. Every "
        f"variant: onnxruntime static quantisation of `centernet-coco80`, uint8 activations, calibrated on the "
        f"{len(calibration)} offline-world views of `envs.calibration`, the head's output convolutions and decoding "
        "left float (as `hsgon models quantize centernet-coco80 --type int8`), one choice changed per row. Matched: "
        "float detections the variant finds again (same label, IoU >= 0.5, each once). CPU ms: median over the "
        "held-out views, one thread (CPU time grows less than wall time with the load, but it grows).",
        "",
        *header,
        *rows,
        "",
        "Why none agrees: `perception_speed.md` (the float model's activation outliers).",
        "",
        "Regenerate: `benchmarks/regenerate.sh int8_variants` (its entry in that script holds the exact command).",
        "",
    ]
    return write_report(args.out, report)


if __name__ == "__main__":
    raise SystemExit(main())
