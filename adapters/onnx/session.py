"""One way to open an ONNX model on the CPU for every onnxruntime adapter (the MiniLM text encoder, the COCO
detectors): the same thread and execution settings, a quiet log, and any load failure as one line naming the file.

onnxruntime is imported only when a session is opened (extra ``onnx``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from hsgon_local.adapters.onnx import SPIN_CHOICES

from hsgon_local.types.errors import import_extra


def import_onnxruntime(what: str) -> Any:
    return import_extra("onnxruntime", "onnx", what)




def open_session(path: Path, threads: int, what: str, load_error: Callable[[str], Exception], spin: str = "off") -> Any:
    """An onnxruntime CPU session on ``path`` with ``threads`` intra-op threads, run sequentially, its workers
    waiting as ``spin`` says (``SPIN_CHOICES``). A file onnxruntime can't load raises ``load_error(detail)`` (the
    first line of its message), so each adapter names it its own way."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1 for the {what}, got {threads}")
    if spin not in SPIN_CHOICES:
        raise ValueError(f"spin must be one of {', '.join(SPIN_CHOICES)} for the {what}, got {spin!r}")
    ort = import_onnxruntime(what)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Worker threads that spin while waiting take the other core from the rest of the robot (and from each
    # other on a 2-core machine): by default they sleep instead, as llama.cpp's OMP_WAIT_POLICY=PASSIVE does. A
    # sleeping worker takes tens of microseconds to wake for each of a model's few hundred operators; "run" lets
    # them spin between the operators of one run and stops them when it ends (onnxruntime's force_spinning_stop),
    # so nothing spins between frames.
    spinning = spin == "run" and threads > 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if spinning:
        options.add_session_config_entry("session.force_spinning_stop", "1")
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types (InvalidProtobuf, Fail, ...)
        detail = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise load_error(detail) from None
