"""Timing spans: every adapter call runs inside one, so an episode reports where its time went.

A span records a stage (``detect``, ``lvlm``, ``segment``, ``rank``, ``render``, ...), the
adapter that served it, seconds, and counters the adapter reported (requests, tokens).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any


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


# Deterministic model-use counts (results' ``queries``): name -> (stage, counter of that stage's spans).
QUERY_COUNTERS = {
    "frames": ("detect", "frames"),
    "lvlm_objects": ("lvlm", "objects"),
    "lvlm_requests": ("lvlm", "requests"),
    "lvlm_cache_hits": ("lvlm", "cache_hits"),
    "lvlm_prompt_tokens": ("lvlm", "prompt_tokens"),
    "lvlm_completion_tokens": ("lvlm", "completion_tokens"),
    "segment_queries": ("segment", "queries"),
    "rank_decisions": ("rank", "decisions"),
    "llm_requests": ("rank", "requests"),
    "llm_prompt_tokens": ("rank", "prompt_tokens"),
    "llm_completion_tokens": ("rank", "completion_tokens"),
}


def totals_dict(timer: Timer) -> dict[str, dict[str, Any]]:
    """A timer's stage totals as plain dicts (what results' timing records)."""
    return {stage: totals.to_dict() for stage, totals in timer.totals().items()}


def query_counts(timing: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Frames, LVLM objects asked, segment and rank queries, tokens: the counters the stages reported."""
    counts = {}
    for key, (stage, counter) in QUERY_COUNTERS.items():
        value = timing.get(stage, {}).get(counter)
        if value is not None:
            counts[key] = int(value) if float(value).is_integer() else value
    return counts


def combined_timing(*timings: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Stage totals of several timers as one, stages in first-seen order; a stage in two sums its numbers."""
    combined: dict[str, dict[str, Any]] = {}
    for timing in timings:
        for stage, entry in timing.items():
            if stage not in combined:
                combined[stage] = dict(entry)
                continue
            for key, value in entry.items():
                if key != "adapter":
                    combined[stage][key] = combined[stage].get(key, 0) + value
    return combined
