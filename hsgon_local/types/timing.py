"""Timing spans: every adapter call runs inside one, so an episode reports where its time went.

A span records a stage (``detect``, ``lvlm``, ``segment``, ``rank``, ``render``, ...), the
adapter that served it, seconds, and counters the adapter reported (requests, tokens).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


@dataclass
class Span:
    stage: str
    adapter: str
    seconds: float = 0.0
    counters: dict[str, float] = field(default_factory=dict)

    def add(self, **counters: float) -> None:
        for key, value in counters.items():
            self.counters[key] = self.counters.get(key, 0.0) + float(value)


@dataclass
class StageTotals:
    adapter: str
    calls: int = 0
    seconds: float = 0.0
    counters: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"adapter": self.adapter, "calls": self.calls, "seconds": self.seconds, **self.counters}


class Timer:
    """Collects spans; ``clock`` is injectable so tests can make time deterministic."""

    def __init__(self, clock: type[time.perf_counter] | None = None) -> None:  # type: ignore[valid-type]
        self._clock = clock or time.perf_counter
        self.spans: list[Span] = []

    @contextmanager
    def span(self, stage: str, adapter: str = "-") -> Iterator[Span]:
        record = Span(stage, adapter)
        start = self._clock()
        try:
            yield record
        finally:
            record.seconds = self._clock() - start
            self.spans.append(record)

    def totals(self) -> dict[str, StageTotals]:
        """Per stage: calls, seconds and summed counters, in the order stages first ran."""
        totals: dict[str, StageTotals] = {}
        for span in self.spans:
            entry = totals.setdefault(span.stage, StageTotals(span.adapter))
            entry.calls += 1
            entry.seconds += span.seconds
            for key, value in span.counters.items():
                entry.counters[key] = entry.counters.get(key, 0.0) + value
        return totals

    def reset(self) -> None:
        self.spans.clear()
