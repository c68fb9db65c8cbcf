"""One way to open an ONNX model on the CPU for every onnxruntime adapter (the MiniLM text encoder, the COCO
detectors): the same thread and execution settings, a quiet log, and any load failure as one line naming the file.

onnxruntime is imported only when a session is opened (extra ``onnx``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from hsgon_local.types.errors import import_extra


def import_onnxruntime(what: str) -> Any:
    return import_extra("onnxruntime", "onnx", what)


def open_session(path: Path, threads: int, what: str, load_error: Callable[[str], Exception]) -> Any:
    """An onnxruntime CPU session on ``path`` with ``threads`` intra-op threads, run sequentially. A file onnxruntime
    can't load raises ``load_error(detail)`` (the first line of its message), so each adapter names it its own way."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1 for the {what}, got {threads}")
    ort = import_onnxruntime(what)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Worker threads that spin while waiting take the other core from the rest of the robot (and from each
    # other on a 2-core machine): they sleep instead, as llama.cpp's OMP_WAIT_POLICY=PASSIVE does.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types (InvalidProtobuf, Fail, ...)
        detail = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise load_error(detail) from None
