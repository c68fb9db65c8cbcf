"""Paired statistics and success by step against hand-computed cases, and on the committed results file."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path
from typing import Any

import pytest

from hsgon_local.bench.stats import (
    bootstrap_interval,
    by_step,
    compare,
    holm,
    mcnemar_exact,
    pair_by_episode,
    paired_bootstrap,
    spl_at,
    success_at,
    success_step,
    verdict,
)

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "benchmarks" / "reports" / "ithor_oracle" / "results.jsonl"


def episode(episode_id: str, walked: list[float], success_step_number: int | None, shortest: float) -> dict[str, Any]:
    """A result record whose steps walk ``walked`` metres and succeed at ``success_step_number``."""
    steps = [{"step": i + 1, "walked": w, "success": success_step_number == i + 1} for i, w in enumerate(walked)]
    succeeded = success_step_number is not None
    path = sum(walked)
    return {"episode_id": episode_id, "steps": steps, "success": succeeded, "shortest_path": shortest,
            "path_length": path, "spl": shortest / max(path, shortest, 1e-9) if succeeded else 0.0}


def test_success_and_spl_at_k_by_hand() -> None:
    record = episode("e", [1.0, 0.5], 2, 1.2)  # found after the second movement, 1.5 m walked, 1.2 m shortest
    assert success_step(record) == 2
    assert [success_at(record, k) for k in (1, 2, 3, 5)] == [False, True, True, True]
    assert spl_at(record, 1) == 0.0
    assert spl_at(record, 2) == pytest.approx(1.2 / 1.5) == spl_at(record, 5)
    short = episode("s", [0.5], 1, 1.0)  # walked less than the shortest path (grid rounding): SPL capped at 1
    assert spl_at(short, 1) == 1.0
    failed = episode("f", [1.0, 1.0, 1.0, 1.0, 1.0], None, 2.0)
    assert not any(success_at(failed, k) for k in range(1, 6)) and spl_at(failed, 5) == 0.0
    zero = episode("z", [0.0], 1, 0.0)
    assert spl_at(zero, 1) == 1.0


def test_by_step_equals_a_hand_count() -> None:
    records = [episode("a", [1.0], 1, 1.0), episode("b", [1.0, 1.0, 2.0], 3, 2.0), episode("c", [1.0] * 5, None, 1.0),
               episode("d", [2.0, 2.0], 2, 2.0)]
    sr, spl = by_step(records, 5)
    assert sr == pytest.approx([1 / 4, 2 / 4, 3 / 4, 3 / 4, 3 / 4])
    # SPL: a 1.0 from k=1; d 2/4 from k=2; b 2/4 from k=3; c never
    assert spl == pytest.approx([1.0 / 4, 1.5 / 4, 2.0 / 4, 2.0 / 4, 2.0 / 4])
    assert by_step([], 3) == ([0.0] * 3, [0.0] * 3)


def test_bad_k_and_missing_steps_are_refused() -> None:
    record = episode("e", [1.0], 1, 1.0)
    for k in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="k must be"):
            success_at(record, k)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no step records"):
        success_at({"episode_id": "x", "success": True}, 1)


def test_mcnemar_exact_by_hand() -> None:
    # discordant pairs only count: 2 vs 1 of 3 -> p = 2 * (C(3,0) + C(3,1)) / 2^3 = 1
    assert mcnemar_exact([1, 1, 1, 0, 0], [0, 0, 1, 0, 1]) == pytest.approx(1.0)
    # 5 vs 0 -> 2 / 32
    assert mcnemar_exact([1] * 5 + [0, 1], [0] * 5 + [0, 1]) == pytest.approx(0.0625)
    # 6 vs 1 of 7 -> 2 * (1 + 7) / 128
    assert mcnemar_exact([1] * 6 + [0], [0] * 6 + [1]) == pytest.approx(0.125)
    # symmetric, and 1 with no discordant pair
    assert mcnemar_exact([0] * 6 + [1], [1] * 6 + [0]) == pytest.approx(0.125)
    assert mcnemar_exact([1, 0, 1], [1, 0, 1]) == 1.0 and mcnemar_exact([], []) == 1.0
    # 10 vs 0: p = 2 / 1024
    assert mcnemar_exact([1] * 10, [0] * 10) == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match="same episodes"):
        mcnemar_exact([1, 0], [1])


def test_paired_bootstrap_by_hand() -> None:
    # identical differences: the interval is a point
    assert paired_bootstrap([1, 1, 0, 0], [0, 0, -1, -1]) == (1.0, 1.0, 1.0)
    assert paired_bootstrap([], []) == (0.0, 0.0, 0.0)
    # differences [1, 0]: a resample's mean is 0, 0.5 or 1 (1/4, 1/2, 1/4): the 95 % interval is [0, 1]
    assert paired_bootstrap([1, 0], [0, 0]) == (0.5, 0.0, 1.0)
    # pairing matters: the same two columns shifted by one episode each are highly correlated
    a = [float(i % 7) for i in range(60)]
    b = [v - 0.5 for v in a]
    delta, low, high = paired_bootstrap(a, b)
    assert (delta, low, high) == (pytest.approx(0.5), pytest.approx(0.5), pytest.approx(0.5))
    # seeded: the same every time, another seed another interval
    noisy_a = [float((i * 7) % 3 == 0) for i in range(50)]
    noisy_b = [float((i * 5) % 4 == 0) for i in range(50)]
    assert paired_bootstrap(noisy_a, noisy_b) == paired_bootstrap(noisy_a, noisy_b)
    assert paired_bootstrap(noisy_a, noisy_b, seed=1) != paired_bootstrap(noisy_a, noisy_b, seed=2)
    delta, low, high = paired_bootstrap(noisy_a, noisy_b)
    assert low <= delta <= high
    with pytest.raises(ValueError, match="same episodes"):
        paired_bootstrap([1.0], [1.0, 0.0])


def test_compare_pairs_by_episode_and_at_k() -> None:
    a = [episode("e1", [1.0], 1, 1.0), episode("e2", [1.0, 1.0], 2, 1.0), episode("e3", [1.0], 1, 0.5),
         episode("only_a", [1.0], 1, 1.0)]
    b = [episode("e3", [1.0] * 5, None, 0.5), episode("e2", [1.0], 1, 1.0), episode("e1", [1.0, 1.0], 2, 1.0)]
    assert [x["episode_id"] for x, _ in pair_by_episode(a, b)] == ["e1", "e2", "e3"]
    full = compare(a, b)
    assert full.episodes == 3
    assert full.delta_sr == pytest.approx(1 / 3) and (full.only_a, full.only_b) == (1, 0)
    # SPL: A (1 + 0.5 + 0.5) / 3, B (0.5 + 1 + 0) / 3
    assert full.delta_spl == pytest.approx((2.0 - 1.5) / 3)
    assert full.mcnemar_p == pytest.approx(1.0)
    first = compare(a, b, k=1)  # after one movement: A found e1, e3; B found e2
    assert first.delta_sr == pytest.approx((2 - 1) / 3) and (first.only_a, first.only_b) == (2, 1)
    assert first.sr_ci[0] <= first.delta_sr <= first.sr_ci[1]
    assert compare(a, b).to_dict()["sr_ci"] == list(full.sr_ci)
    with pytest.raises(ValueError, match="twice"):
        compare(a + [a[0]], b)


def test_verdict_says_beats_only_when_the_interval_excludes_zero() -> None:
    assert verdict("A", "B", 0.1, (0.02, 0.2)).startswith("A beats B")
    assert verdict("A", "B", -0.1, (-0.2, -0.01)) == ("B beats A on SR (+0.100, paired 95 % interval [+0.010, +0.200] "
                                                       "excludes 0).")
    text = verdict("A", "B", 0.05, (-0.01, 0.1))
    assert "beats" not in text and "do not show a difference between A and B" in text
    assert "beats" not in verdict("A", "B", 0.0, (0.0, 0.0))  # touching 0 is not excluding it


def test_spl_at_the_budget_equals_the_recorded_spl_on_real_results() -> None:
    if not COMMITTED.exists():
        pytest.skip(f"{COMMITTED} is not there")
    records = [r for r in map(json.loads, COMMITTED.read_text().splitlines()) if "job" in r]
    assert len(records) > 100
    budget = max(r["num_steps"] for r in records)
    for record in records:
        assert success_at(record, budget) == record["success"]
        assert math.isclose(spl_at(record, budget), record["spl"], abs_tol=2e-6), record["job"]


def test_bootstrap_interval() -> None:
    rng = random.Random(11)
    for n in (1, 2, 5, 30, 180):
        for p in (0.1, 0.5, 0.9):
            values = [1.0 if rng.random() < p else 0.0 for _ in range(n)]
            mean = sum(values) / n
            lo, hi = bootstrap_interval(values)
            assert min(values) <= lo <= mean <= hi <= max(values), (n, p, lo, mean, hi)
            assert bootstrap_interval(values) == (lo, hi)  # seeded: the same every time
            assert bootstrap_interval(list(values), seed=0) == (lo, hi)
        spl = [rng.uniform(0, 1) for _ in range(n)]
        lo, hi = bootstrap_interval(spl)
        assert lo <= sum(spl) / n <= hi
    assert bootstrap_interval([]) == (0.0, 0.0)
    assert bootstrap_interval([0.25] * 7) == (0.25, 0.25)
    spread = [rng.uniform(0, 1) for _ in range(40)]
    assert bootstrap_interval(spread, seed=1) != bootstrap_interval(spread, seed=2)  # the seed is used
    many = [float(i % 2) for i in range(40)]
    wide, narrow = bootstrap_interval(many[:10]), bootstrap_interval(many * 10)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]
    a, b = [rng.uniform(0, 1) for _ in range(30)], [rng.uniform(0, 1) for _ in range(30)]
    assert paired_bootstrap(a, b)[1:] == bootstrap_interval([x - y for x, y in zip(a, b, strict=True)])  # one resampler


def test_holm_against_a_hand_computed_case() -> None:
    # sorted 0.01, 0.02, 0.03, 0.04 (m = 4): x4 = 0.04, x3 = 0.06, x2 = 0.06, x1 = 0.04 -> running max 0.04, 0.06,
    # 0.06, 0.06; given out of order, each comes back in its own place
    assert holm([0.03, 0.01, 0.04, 0.02]) == pytest.approx([0.06, 0.04, 0.06, 0.06])
    # 0.001 x 3 = 0.003; 0.2 x 2 = 0.4; 0.6 x 1 = 0.6 (already monotone); a large one is capped at 1
    assert holm([0.6, 0.001, 0.2]) == pytest.approx([0.6, 0.003, 0.4])
    assert holm([0.5, 0.5]) == pytest.approx([1.0, 1.0]) and holm([]) == [] and holm([0.2]) == [0.2]
