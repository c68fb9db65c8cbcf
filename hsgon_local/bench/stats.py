"""Paired statistics for comparing rankers on the same episodes, and success by step (SR@k, SPL@k).

Two methods run on the same episodes are compared episode by episode: the difference in SR and SPL with
a 95 % paired-bootstrap interval (episodes resampled with replacement, both methods' outcomes kept
together, seeded so a report is reproducible) and McNemar's exact two-sided p for the success pairs. One
method "beats" another only when the paired interval excludes 0 (``verdict``), and a report says so only for its
one declared primary comparison; the others are exploratory, their p-values Holm-adjusted per family (``holm``).

SR@k and SPL@k count only the first k movements of an episode, read from its step records: success is
the first step whose ``success`` is true, if it is among the first k; SPL@k uses the metres ``walked`` up
to that step and the episode's ``shortest_path``. At k = the budget they are the episode's SR and SPL.

Refused: pairs of different lengths, records without steps where steps are needed, k < 1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

BOOTSTRAP_SAMPLES = 1000
BOOTSTRAP_SEED = 0
LEVEL = 0.95


# ---------------------------------------------------------------- success by step


def _steps(record: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    steps = record.get("steps")
    if not isinstance(steps, list):
        raise ValueError(f"record {record.get('job', record.get('episode_id', '?'))!r} has no step records")
    return steps


def _check_k(k: int) -> None:
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be a whole number of movements >= 1, got {k!r}")


def success_step(record: Mapping[str, Any]) -> int | None:
    """The number (1-based) of the movement after which the episode succeeded, or None."""
    for number, step in enumerate(_steps(record), start=1):
        if step.get("success"):
            return number
    return None


def success_at(record: Mapping[str, Any], k: int) -> bool:
    """Whether the episode succeeded within its first ``k`` movements."""
    _check_k(k)
    step = success_step(record)
    return step is not None and step <= k


def spl_at(record: Mapping[str, Any], k: int) -> float:
    """SPL counting only the first ``k`` movements: shortest / max(walked up to the success, shortest)."""
    _check_k(k)
    step = success_step(record)
    if step is None or step > k:
        return 0.0
    walked = sum(float(s["walked"]) for s in _steps(record)[:step])
    shortest = float(record["shortest_path"])
    longest = max(walked, shortest)
    return shortest / longest if longest > 0 else 1.0


def by_step(records: Sequence[Mapping[str, Any]], budget: int) -> tuple[list[float], list[float]]:
    """(SR@k, SPL@k) for k = 1 .. budget over a group of episodes."""
    _check_k(budget)
    if not records:
        return [0.0] * budget, [0.0] * budget
    sr = [float(np.mean([success_at(r, k) for r in records])) for k in range(1, budget + 1)]
    spl = [float(np.mean([spl_at(r, k) for r in records])) for k in range(1, budget + 1)]
    return sr, spl


# ---------------------------------------------------------------- paired comparisons


def bootstrap_interval(values: Sequence[float], seed: int = BOOTSTRAP_SEED,
                       samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    """The 95 % percentile interval of the mean of ``values`` over ``samples`` resamples with replacement (seeded):
    the one bootstrap of the reports, for a method's SR and SPL and for a paired difference alike."""
    if len(values) == 0:
        return (0.0, 0.0)
    array = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = np.sort(array[rng.integers(0, len(array), size=(samples, len(array)))].mean(axis=1))
    tail = (1.0 - LEVEL) / 2
    return (float(means[int(tail * samples)]), float(means[int((1.0 - tail) * samples) - 1]))


def paired_bootstrap(a: Sequence[float], b: Sequence[float], seed: int = BOOTSTRAP_SEED,
                     samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float, float]:
    """(mean(a) - mean(b), low, high): the interval of the difference over resamples of the episode pairs (the
    same indices for both methods)."""
    if len(a) != len(b):
        raise ValueError(f"paired values need the same episodes: {len(a)} vs {len(b)}")
    if not a:
        return (0.0, 0.0, 0.0)
    differences = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return (float(differences.mean()), *bootstrap_interval(differences, seed, samples))


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> float:
    """McNemar's exact two-sided p: of the discordant pairs (one succeeded, the other not), how unlikely a
    split at least this uneven is when either side is equally likely (binomial, p = 1/2). 1.0 with none."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need the same episodes: {len(a)} vs {len(b)}")
    only_a = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    only_b = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family's p-values, in the given order: the i-th smallest (from 0) is
    multiplied by (m - i), kept at least as large as every smaller one's adjusted value, capped at 1. Rejecting
    where the adjusted p is below a level controls the family-wise error rate at that level."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (m - rank) * float(p_values[index])))
        adjusted[index] = running
    return adjusted


@dataclass(frozen=True)
class PairedComparison:
    """Method A minus method B over the episodes both ran."""

    episodes: int
    delta_sr: float
    sr_ci: tuple[float, float]
    delta_spl: float
    spl_ci: tuple[float, float]
    mcnemar_p: float
    only_a: int  # episodes A solved and B did not
    only_b: int

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "delta_sr": self.delta_sr, "sr_ci": list(self.sr_ci),
                "delta_spl": self.delta_spl, "spl_ci": list(self.spl_ci), "mcnemar_p": self.mcnemar_p,
                "only_a": self.only_a, "only_b": self.only_b}


def pair_by_episode(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> list[tuple[Any, Any]]:
    """Records of the episodes both groups ran, in A's order (an episode id twice in a group is refused)."""
    def index(group: Sequence[Mapping[str, Any]]) -> dict[str, Mapping[str, Any]]:
        out: dict[str, Mapping[str, Any]] = {}
        for record in group:
            if record["episode_id"] in out:
                raise ValueError(f"episode {record['episode_id']!r} appears twice in one group: pairs are ambiguous")
            out[record["episode_id"]] = record
        return out

    b_index = index(b)
    return [(r, b_index[e]) for e, r in index(a).items() if e in b_index]


def compare(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]], k: int | None = None,
            seed: int = BOOTSTRAP_SEED) -> PairedComparison:
    """A vs B on their shared episodes, at the full budget (``k=None``: the records' own SR and SPL) or at k."""
    pairs = pair_by_episode(a, b)

    def outcome(record: Mapping[str, Any]) -> tuple[bool, float]:
        if k is None:
            return bool(record["success"]), float(record["spl"])
        return success_at(record, k), spl_at(record, k)

    a_out = [outcome(x) for x, _ in pairs]
    b_out = [outcome(y) for _, y in pairs]
    a_success, b_success = [s for s, _ in a_out], [s for s, _ in b_out]
    d_sr, sr_lo, sr_hi = paired_bootstrap([float(s) for s in a_success], [float(s) for s in b_success], seed)
    d_spl, spl_lo, spl_hi = paired_bootstrap([v for _, v in a_out], [v for _, v in b_out], seed)
    only_a = sum(1 for x, y in zip(a_success, b_success, strict=True) if x and not y)
    only_b = sum(1 for x, y in zip(a_success, b_success, strict=True) if y and not x)
    return PairedComparison(len(pairs), d_sr, (sr_lo, sr_hi), d_spl, (spl_lo, spl_hi),
                            mcnemar_exact(a_success, b_success), only_a, only_b)


def verdict(a: str, b: str, delta: float, interval: tuple[float, float], what: str = "SR") -> str:
    """A sentence that says "A beats B" only when the paired interval excludes 0."""
    low, high = interval
    if high < 0:  # said from the winner's side: its difference and interval are positive
        a, b, delta, low, high = b, a, -delta, -high, -low
    if low > 0:
        return f"{a} beats {b} on {what} ({delta:+.3f}, paired 95 % interval [{low:+.3f}, {high:+.3f}] excludes 0)."
    return (f"The results do not show a difference between {a} and {b} on {what} ({delta:+.3f}, paired 95 % interval "
            f"[{low:+.3f}, {high:+.3f}] includes 0).")
