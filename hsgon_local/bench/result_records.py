"""What a line of a results file must hold, checked once when the file is read (``benchmark report``, ``--resume``).

A results file (``hsgon_results/v2``) is a header line (``{"format": ..., "header": {...}}``) and one record per
job. Each field a record has is checked for its type and range: SPL a finite number in [0, 1], success a bool,
lengths finite and >= 0, step counts whole and >= 0, each step an object with ``walked`` metres and a bool
``success``. A report also needs the fields it computes from (``REPORT_FIELDS``), so it refuses a record that lacks
one, and a file without a header line. Messages name the file, the line and the field.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

RESULTS_FORMAT = "hsgon_results/v2"
REPORT_FIELDS = ("episode_id", "ranker", "setting", "success", "spl", "shortest_path", "path_length", "num_steps", "steps")


def _text(value: Any) -> str | None:
    return None if isinstance(value, str) else "a string"


def _bool(value: Any) -> str | None:
    return None if isinstance(value, bool) else "true or false"


def _number(low: float, high: float) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        ok = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
              and low <= value <= high)
        return None if ok else f"a finite number in [{low:g}, {high:g}]"
    return check


def _whole(low: int, high: int) -> Callable[[Any], str | None]:
    def check(value: Any) -> str | None:
        ok = not isinstance(value, bool) and isinstance(value, int) and low <= value <= high
        return None if ok else f"a whole number in {low}..{high}"
    return check


def _optional_text(value: Any) -> str | None:
    return None if value is None or isinstance(value, str) else "a string or null"


def _table(value: Any) -> str | None:
    return None if isinstance(value, Mapping) else "an object"


def _steps(value: Any) -> str | None:
    if not isinstance(value, list):
        return "a list of step objects"
    for number, step in enumerate(value, start=1):
        if not isinstance(step, Mapping):
            return f"a list of step objects (step {number} is not one)"
        walked, success = step.get("walked", 0.0), step.get("success", False)
        if _number(0.0, 1e6)(walked) is not None:
            return f"a list of steps whose 'walked' is metres >= 0 (step {number} has {walked!r})"
        if not isinstance(success, bool):
            return f"a list of steps whose 'success' is true or false (step {number} has {success!r})"
    return None


FIELD_CHECKS: dict[str, Callable[[Any], str | None]] = {
    "job": _text, "episode_id": _text, "scene": _text, "target": _text, "ranker": _text, "setting": _text,
    "label": _text, "config_digest": _text, "category": _optional_text,
    "success": _bool,
    "spl": _number(0.0, 1.0),
    "shortest_path": _number(0.0, 1e6), "path_length": _number(0.0, 1e6),
    "num_steps": _whole(0, 10_000), "fallbacks": _whole(0, 10_000_000), "max_steps": _whole(1, 10_000),
    "steps": _steps, "config": _table, "graph": _table, "queries": _table,
}


def record_problem(record: Mapping[str, Any], for_report: bool) -> str | None:
    """What is wrong with one result record, as ``field 'spl' must be ...``, or None."""
    required = ("job", "success") + (REPORT_FIELDS if for_report else ())
    missing = [name for name in required if name not in record]
    if missing:
        return f"not a result record (no {', '.join(repr(m) for m in missing)})"
    for name, check in FIELD_CHECKS.items():
        if name in record:
            wanted = check(record[name])
            if wanted is not None:
                return f"field {name!r} must be {wanted}, got {_shown(record[name])}"
    if for_report and record["num_steps"] != len(record["steps"]):
        return f"field 'num_steps' is {record['num_steps']} but the record lists {len(record['steps'])} steps"
    return None


def header_problem(header: Mapping[str, Any]) -> str | None:
    """What is wrong with a header line, or None (the format version must be the one this version writes)."""
    if header.get("format") != RESULTS_FORMAT:
        return (f"is a header of results format {str(header.get('format'))[:40]!r}, which this version does not read "
                f"(it reads {RESULTS_FORMAT}); rerun the benchmark with this version")
    if not isinstance(header.get("header", {}), Mapping):
        return "is a header whose 'header' is not an object"
    return None


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "..."
