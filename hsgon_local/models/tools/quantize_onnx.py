"""An int8 copy of a registry ONNX detector (CenterNet): onnxruntime's static quantisation, calibrated on
frames of the offline world, written into the user's model folder and recorded in the user registry.

Calibration: the views of ``hsgon_local.envs.calibration`` (three yaws from the start of every sixth packaged iTHOR scene,
224 x 224, the offline renderer), preprocessed exactly as the detector preprocesses a frame, min/max ranges.
Weights per channel int8, activations uint8, QDQ format (onnxruntime fuses it into QLinearConv etc.). The
detection head's last convolutions and the in-graph decoding after them (sigmoid, peak max-pool, top-k,
box arithmetic) stay float: quantising the score map to 8 bits before the peak test loses every
detection. The copy has the float model's inputs and outputs, so the same adapter loads it
(``--detector-model centernet-coco80-int8``), and like every registry file it is refused when its sha256 is
not the user registry's. benchmarks/reports/perception_speed.md measures its speed and its agreement with
the float model on the real frames.

This module writes one file and one registry entry; it never downloads, and it refuses to overwrite a
recorded copy unless asked. onnx and onnxruntime's quantisation tools are imported lazily (extra ``quantize``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.models.registry import (
    ModelEntry,
    Registry,
    is_user_recorded,
    load_registry,
    record_user_copy,
)
from hsgon_local.models.tools.quantize import writable_model_folder
from hsgon_local.types.errors import UserError, missing_extra
from hsgon_local.types.files import replacing

# registry detector -> how its adapter turns a frame into the input tensor (the adapter's own preprocessing)
QUANTISABLE = ("centernet-coco80",)


class OnnxQuantizeError(UserError):
    """A copy that can't be made: not a quantisable detector, a copy already recorded, missing packages."""


@dataclass(frozen=True)
class QuantizedDetector:
    entry: ModelEntry
    path: Path
    registry_path: Path
    calibration_frames: int


def copy_name(source: str) -> str:
    """``centernet-coco80`` -> ``centernet-coco80-int8``."""
    return f"{source}-int8"


def head_nodes(model: Any) -> set[str]:
    """Names of the nodes that stay float: from each graph output back through non-convolutions to the
    convolutions that end the head (each with the depthwise convolution feeding only it, as in a separable
    convolution), and everything between them and the outputs."""
    nodes = list(model.graph.node)
    producer = {output: node for node in nodes for output in node.output}
    readers: dict[str, int] = {}
    for node in nodes:
        for name in node.input:
            readers[name] = readers.get(name, 0) + 1
    kept: set[str] = set()
    stack = [producer[o.name] for o in model.graph.output if o.name in producer]
    while stack:
        node = stack.pop()
        if node.name in kept:
            continue
        kept.add(node.name)
        if node.op_type == "Conv":
            feeding = producer.get(node.input[0])
            if feeding is not None and feeding.op_type == "Conv" and readers.get(feeding.output[0]) == 1:
                kept.add(feeding.name)
            continue
        stack.extend(producer[name] for name in node.input if name in producer)
    return kept


def _import_quantization() -> Any:
    try:
        import onnx  # noqa: F401 - the quantiser needs it
        from onnxruntime import quantization
    except ImportError:
        raise missing_extra("onnx onnxruntime", "quantize", "quantising an ONNX detector") from None
    return quantization


@dataclass(frozen=True)
class QuantizationChoices:
    """onnxruntime ``quantize_static``'s choices: the defaults are what ``models quantize --type int8`` writes;
    benchmarks/int8_variants.py measures the others."""

    method: str = "MinMax"  # CalibrationMethod: MinMax, Percentile, Entropy
    quant_format: str = "QDQ"  # QuantFormat: QDQ, QOperator
    per_channel: bool = True
    reduce_range: bool = False  # 7-bit weights
    weight_type: str = "QInt8"  # QuantType: QInt8 (u8s8), QUInt8 (u8u8)
    op_types: tuple[str, ...] = ()  # only these operators quantised (empty: all onnxruntime can)
    float_head: bool = True  # the head's output convolutions and the decoding after them stay float (head_nodes)


def quantize_model(source: Path, target: Path, input_name: str, tensors: Sequence[np.ndarray],
                   choices: QuantizationChoices = QuantizationChoices()) -> None:
    """Static int8 quantisation of ``source`` into ``target``, calibrated on ``tensors`` (the model's inputs)."""
    quantization = _import_quantization()
    import onnx
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Frames(quantization.CalibrationDataReader):
        def __init__(self) -> None:
            self._next: Iterator[np.ndarray] = iter(tensors)

        def get_next(self) -> dict[str, np.ndarray] | None:
            tensor = next(self._next, None)
            return None if tensor is None else {input_name: tensor}

    with tempfile.TemporaryDirectory(prefix="hsgon-quant-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        kept_float = sorted(head_nodes(onnx.load(str(prepared)))) if choices.float_head else []
        quantization.quantize_static(
            str(prepared), str(target), Frames(), quant_format=getattr(quantization.QuantFormat, choices.quant_format),
            per_channel=choices.per_channel, reduce_range=choices.reduce_range,
            activation_type=quantization.QuantType.QUInt8, weight_type=getattr(quantization.QuantType, choices.weight_type),
            calibrate_method=getattr(quantization.CalibrationMethod, choices.method), nodes_to_exclude=kept_float,
            op_types_to_quantize=list(choices.op_types) or None,
            # MinMax keeps every frame's intermediate outputs until the end without a bound: 16 at a time
            extra_options={"CalibMaxIntermediateOutputs": 16})


def _preprocessor(path: Path) -> tuple[str, Callable[[np.ndarray], np.ndarray]]:
    from hsgon_local.adapters.onnx.detectors import CenterNetDetector

    detector = CenterNetDetector(path)
    return detector.input_name, detector.tensor


def quantize_detector(
    name: str,
    registry: Registry | None = None,
    folder: str | Path | None = None,
    replace: bool = False,
    frames: Sequence[np.ndarray] = (),
) -> QuantizedDetector:
    """Write an int8 copy of registry detector ``name`` into ``folder`` (default: the user's model folder) and
    record it in that folder's user registry, calibrated on ``frames`` (RGB uint8; the CLI passes
    ``envs.calibration.calibration_frames()``: the tools don't reach into the world themselves)."""
    if name not in QUANTISABLE:
        raise OnnxQuantizeError(f"{name!r}: only {', '.join(QUANTISABLE)} can be quantised to int8 here")
    registry = registry or load_registry()
    source = registry.get(name)
    base = writable_model_folder(folder)
    new_name = copy_name(name)
    if not replace and is_user_recorded(new_name, base):
        raise OnnxQuantizeError(f"{new_name} is already recorded in {base}: use it by that name, or pass replace")
    source_path = source.resolve(verify=True)
    input_name, tensor = _preprocessor(source_path)
    views = list(frames)
    if not views:
        raise OnnxQuantizeError("no calibration frames given: pass envs.calibration.calibration_frames()")
    target = base / new_name / f"{Path(source.file).stem}.int8.onnx"
    with replacing(target) as partial:  # an earlier copy stays whole until the new one is complete
        quantize_model(source_path, partial, input_name, [tensor(frame) for frame in views])
    entry, registry_path = record_user_copy(
        source, source_path, new_name, target, base, file_format="onnx", replace=replace, requires=source.requires,
        description=(f"{name} quantised to int8 (onnxruntime static quantisation, QDQ, per-channel weights, calibrated "
                     f"on {len(views)} offline-world views; the head's output convolutions and decoding stay float); "
                     "same inputs and outputs: benchmarks/reports/perception_speed.md measures speed and agreement"),
        conversion=f"hsgon models quantize {name} --type int8",
    )
    return QuantizedDetector(entry, target, registry_path, len(views))
