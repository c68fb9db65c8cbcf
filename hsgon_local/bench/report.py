"""``hsgon benchmark report``: a Table-3-shaped report from one or more results files.

Per episode set (the scene file the runs used), setting and method (rows are never pooled across
configurations): SR and SPL with the episode count and a 95 % bootstrap interval (seeded, so the report
is reproducible); the references, named as such in every table (``oracle``: the oracle reference, which ranks
the agent's own candidates by the true distance and is not an optimum: a ranker can beat it; ``random``: the
chance reference) and the headroom between them; first, the report's one primary comparison (``--primary
A:B:METRIC:SETTING``, else a default its header states), the only place it says "A beats B", and only when the
paired interval excludes 0; for every method the exploratory paired comparison with random and with semantic
over the same episodes (differences in SR and SPL with paired 95 % intervals, McNemar's exact p, Holm-adjusted
per family: ``hsgon_local.bench.stats``); SR@k and SPL@k tables and curves (success counting only the first k
movements; SR@1 is the first-choice, ranking-quality figure); sentences saying what the numbers show; the
small/movable vs large/stationary split (Tables 4-5); wall time per episode and per stage (from the timing
file, when present). The paper's numbers sit beside ours as a different experiment, and only beside the
same method: a local model's LLM row is named after its model and never carries the paper's GPT-4o row.
Markdown, CSV, JSON and PNG charts.
"""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.bench.benchmark import ResultsFileError, mean_stage_seconds, read_results_file, read_timing_file
from hsgon_local.bench.stats import (
    BOOTSTRAP_SAMPLES,
    BOOTSTRAP_SEED,
    bootstrap_interval,
    by_step,
    compare,
    holm,
    mcnemar_exact,
    pair_by_episode,
    paired_bootstrap,
    success_at,
    verdict,
)
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import replacing, write_atomic

RANKER_LABELS = {
    "semantic": "HSG-ON-semantic", "llm": "HSG-ON-LLM", "likelihood": "HSG-ON-likelihood",
    "nonhier": "Non-hierarchical", "random": "Random workspace (chance reference)", "nearest": "Nearest workspace",
    "oracle": "Oracle workspace (oracle reference)", "vlfm": "VLFM-style frontier",
    "cooccurrence": "LLM co-occurrence", "lgx": "LGX-style (LLM picks an object)",
}
# The references every benchmark runs: neither bounds anything (random beats the oracle on some sets).
REFERENCE_KINDS = {
    "oracle": "oracle reference (ranks the agent's candidates by the true distance; not an optimum)",
    "random": "chance reference",
}
REFERENCE_NAMES = {"oracle": "oracle reference", "random": "chance reference"}  # a row's ``reference``
REFERENCES = ("random", "semantic")  # every method is compared, paired, with these
PAPER_MODEL = "gpt-4o"  # the paper's LLM rows are GPT-4o's: only a GPT-4o row of ours sits beside them
# The paper's Table 3: full perception (YOLOv8, GPT-4o, LangSAM, BLIP) in AI2-THOR. Not our experiment.
PAPER_TABLE3 = {
    ("llm", "constrained"): (0.4859, 0.4720), ("semantic", "constrained"): (0.4326, 0.2225),
    ("nonhier", "constrained"): (0.2697, 0.1364), ("llm", "unconstrained"): (0.7360, 0.4787),
    ("semantic", "unconstrained"): (0.6854, 0.4433),
}
PAPER_BASELINES_CONSTRAINED_SR = {"VLFM": 0.3833, "PixNav": 0.3764, "LGX": 0.3202, "GAMap": 0.2090}


def method_label(record: dict[str, Any]) -> str:
    """The paper's name for the ranker, plus the model that served it (``HSG-ON-LLM (smollm2-...)``)."""
    ranker = record["ranker"]
    label = str(record.get("label", ranker))
    model = label[len(ranker):].strip() if label.startswith(ranker) else ""
    return f"{RANKER_LABELS.get(ranker, ranker)} {model}".strip()


def model_of(record: dict[str, Any]) -> str:
    """The model that served the ranker, from its label (``llm (gpt-4o)`` -> ``gpt-4o``), or ''."""
    ranker, label = record["ranker"], str(record.get("label", record["ranker"]))
    return label[len(ranker):].strip().strip("()") if label.startswith(ranker) else ""


def paper_numbers(ranker: str, model: str, setting: str) -> tuple[float, float] | None:
    """The paper's (SR, SPL) for the same method, or None: a local model's LLM row gets none (GPT-4o's is not its)."""
    if ranker == "llm" and model.lower() != PAPER_MODEL:
        return None
    return PAPER_TABLE3.get((ranker, setting))


def episode_set(record: dict[str, Any]) -> str:
    """Which episode set a record belongs to: the scene file its run used (read from its header or its own config)."""
    return str(record.get("episode_set") or "episodes")


@dataclass(frozen=True)
class Analysis:
    """What a report prints: its rows, its one primary comparison (None: nothing to compare) and the families its
    exploratory p-values are Holm-adjusted in."""

    rows: list[dict[str, Any]]
    primary: dict[str, Any] | None
    families: list[dict[str, Any]]


def summarise(records: list[dict[str, Any]], timings: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """The rows of ``analyse`` (with the default primary comparison left out of the Holm families)."""
    return analyse(records, timings).rows


def analyse(records: list[dict[str, Any]], timings: dict[str, dict[str, Any]] | None = None,
            primary: PrimarySpec | None = None) -> Analysis:
    """One row per (episode set, method, setting, configuration), in first-seen order: two configurations are
    never pooled. Each row carries SR@k / SPL@k and its paired comparisons with random and semantic; then the
    primary comparison (``primary``, else the default) and the Holm families of every other one."""
    groups: dict[tuple[str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        key = (episode_set(record), method_label(record), record["setting"], str(record.get("config_digest", "")))
        groups[key].append(record)
    labels = [(set_name, label, setting) for set_name, label, setting, _ in groups]
    rows = []
    for (set_name, label, setting, config_digest), group in groups.items():
        ranker, base_label = group[0]["ranker"], label
        if labels.count((set_name, label, setting)) > 1:  # same method name, another configuration: say which
            label = _configuration_label(groups, (set_name, label, setting, config_digest))
        success = [1.0 if r["success"] else 0.0 for r in group]
        spl = [float(r["spl"]) for r in group]
        budget = budget_of(group)
        sr_at_k, spl_at_k = by_step(group, budget)
        first = [1.0 if success_at(r, 1) else 0.0 for r in group]
        row: dict[str, Any] = {
            "method": label, "ranker": ranker, "setting": setting, "episodes": len(group), "set": set_name,
            "base_method": base_label, "constrained_rule": _rule(group[0]),
            "config_digest": config_digest, "reference": REFERENCE_NAMES.get(ranker), "model": model_of(group[0]),
            "sr": _mean(success), "sr_ci": bootstrap_interval(success), "spl": _mean(spl), "spl_ci": bootstrap_interval(spl),
            "budget": budget, "sr_at_k": sr_at_k, "spl_at_k": spl_at_k, "sr_at_1_ci": bootstrap_interval(first),
            "mean_steps": _mean([r["num_steps"] for r in group]),
            "mean_path_m": _mean([r["path_length"] for r in group]),
            "fallbacks": sum(r.get("fallbacks", 0) for r in group),
            "_records": group,
        }
        for category in ("small/movable", "large/stationary"):
            part = [r for r in group if r.get("category") == category]
            row[f"{category} n"] = len(part)
            row[f"{category} sr"] = _mean([1.0 if r["success"] else 0.0 for r in part])
            row[f"{category} spl"] = _mean([float(r["spl"]) for r in part])
        if timings:
            _add_timing(row, [timings[r["job"]] for r in group if r["job"] in timings])
        paper = paper_numbers(ranker, row["model"], setting)
        row["paper_sr"], row["paper_spl"] = paper if paper else (None, None)
        rows.append(row)
    _add_comparisons(rows)
    chosen = primary_comparison(rows, primary)
    families = add_holm_families(rows, chosen)
    for row in rows:
        del row["_records"]
    return Analysis(rows, chosen, families)


def _configuration_label(groups: dict[tuple[str, str, str, str], list[dict[str, Any]]],
                         key: tuple[str, str, str, str]) -> str:
    """A method's label where another configuration shares its name: by its constrained rule when that is what
    tells them apart, else by its configuration digest."""
    set_name, label, setting, config_digest = key
    twins = [k for k in groups if k[:3] == key[:3]]
    rules = [_rule(groups[k][0]) for k in twins]
    if len(set(rules)) == len(rules):
        return f"{label} [{_rule(groups[key][0])} rule]"
    return f"{label} [config {config_digest[:8]}]"


def _rule(record: dict[str, Any]) -> str:
    return str(record.get("constrained_rule") or "path")


def budget_of(group: list[dict[str, Any]]) -> int:
    """The movement budget of a group: its protocol's max_steps where the records know it, else the most steps run."""
    known = [r["max_steps"] for r in group if isinstance(r.get("max_steps"), int)]
    return max(known or [max([int(r.get("num_steps", 0)) for r in group] + [1])])


def reference_rows(rows: list[dict[str, Any]], row: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The first random and semantic rows of the same set and setting (what a row is compared with). A reference
    row is compared only with the references before it (semantic with random, random with none): no pair twice."""
    wanted = REFERENCES[:REFERENCES.index(row["ranker"])] if row["ranker"] in REFERENCES else REFERENCES
    found: dict[str, dict[str, Any]] = {}
    for same_rule in (True, False):  # a reference under the row's own constrained rule first
        for other in rows:
            if (other["set"], other["setting"]) == (row["set"], row["setting"]) and other["ranker"] in wanted and (
                    not same_rule or other["constrained_rule"] == row["constrained_rule"]):
                found.setdefault(other["ranker"], other)
    return found


def configuration_twins(rows: list[dict[str, Any]], row: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The earlier rows of the same method (name) in the same set and setting under another configuration (e.g.
    the constrained rule, the room layer off): each is paired with it, keyed by its label."""
    found: dict[str, dict[str, Any]] = {}
    for other in rows:
        if other is row:
            break
        if (other["set"], other["setting"], other["base_method"]) == (row["set"], row["setting"], row["base_method"]):
            found[other["method"]] = other
    return found


def _add_comparisons(rows: list[dict[str, Any]]) -> None:
    """Each row against random and semantic on their shared episodes, and against its own method's earlier
    configurations, at the full budget and at SR@1."""
    for row in rows:
        row["comparisons"] = {}
        references = reference_rows(rows, row)
        twins = {k: v for k, v in configuration_twins(rows, row).items() if all(v is not r for r in references.values())}
        for name, reference in {**references, **twins}.items():
            if reference is row:
                continue
            try:
                full = compare(row["_records"], reference["_records"])
                first = compare(row["_records"], reference["_records"], k=1)
            except ValueError as exc:  # an episode twice in one configuration: the files were edited or mixed
                raise ResultsFileError(f"{row['method']} ({row['setting']}) can't be paired with {reference['method']}: "
                                       f"{exc}; give each episode once per configuration") from None
            row["comparisons"][name] = {"method": reference["method"], "full": full.to_dict(), "at_1": first.to_dict()}


# ---------------------------------------------------------------- the primary comparison and the Holm families

PRIMARY_SYNTAX = ("A:B:METRIC:SETTING (A, B: a ranker name or a full row label; METRIC: SR, SPL or SR@K; "
                  "SETTING: constrained or unconstrained)")
# Without --primary: the comparison the benchmark exists for (does the semantic ranker beat chance?), at the paper's
# metric, unconstrained first (the paper's main setting for the local rankers' ranking), else constrained.
DEFAULT_PRIMARY = (("semantic", "random", "SR", "unconstrained"), ("semantic", "random", "SR", "constrained"))
SETTING_NAMES = ("constrained", "unconstrained")
FAMILY_RULE = ("for one episode set, setting and metric (SR, SR@1): every comparison of the exploratory table (each "
               "method against random and against semantic), the primary comparison excepted")


class PrimaryError(UserError, ValueError):
    """A ``--primary`` that is malformed, names nothing in the results or more than one comparison; names the part."""


@dataclass(frozen=True)
class PrimarySpec:
    """``--primary A:B:METRIC:SETTING``: the comparison a report exists for."""

    a: str
    b: str
    metric: str  # SR, SPL or SR@K
    setting: str

    @property
    def k(self) -> int | None:
        """The movements counted (SR@K), None for the full budget (SR, SPL)."""
        return int(self.metric[3:]) if self.metric.startswith("SR@") else None

    def text(self) -> str:
        return f"{self.a}:{self.b}:{self.metric}:{self.setting}"


def parse_primary(text: str) -> PrimarySpec:
    """The parts of ``--primary``; a malformed one is refused naming the part (the results are not read yet)."""
    parts = [part.strip() for part in str(text).split(":")]
    if len(parts) != 4:
        raise PrimaryError(f"--primary wants {PRIMARY_SYNTAX}, got {str(text)[:80]!r}")
    a, b, metric, setting = parts
    for part, value in (("A", a), ("B", b)):
        if not value:
            raise PrimaryError(f"--primary: {part} is empty; it wants {PRIMARY_SYNTAX}")
    metric = metric.upper()
    k = metric[3:]
    if metric not in ("SR", "SPL") and not (metric.startswith("SR@") and k.isdigit() and k.isascii()
                                              and 1 <= int(k) <= 100 and not k.startswith("0")):
        raise PrimaryError(f"--primary: METRIC must be SR, SPL or SR@K (K = 1 .. the movement budget), "
                           f"got {parts[2][:40]!r}")
    if setting not in SETTING_NAMES:
        raise PrimaryError(f"--primary: SETTING must be constrained or unconstrained, got {setting[:40]!r}")
    if a == b:
        raise PrimaryError(f"--primary: A and B are both {a[:60]!r}; a comparison needs two rows")
    return PrimarySpec(a, b, metric, setting)


def _named(rows: list[dict[str, Any]], name: str, setting: str) -> list[dict[str, Any]]:
    return [r for r in rows if r["setting"] == setting and name in (r["ranker"], r["method"])]


def resolve_primary(spec: PrimarySpec, rows: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The two rows ``spec`` names: each part must name rows of the setting, and together exactly one pair in one
    episode set; else refused naming the part."""
    if not any(r["setting"] == spec.setting for r in rows):
        settings = ", ".join(dict.fromkeys(r["setting"] for r in rows))
        raise PrimaryError(f"--primary: SETTING {spec.setting!r} has no rows in the results (they hold: {settings})")
    found = {}
    for part, name in (("A", spec.a), ("B", spec.b)):
        found[part] = _named(rows, name, spec.setting)
        if not found[part]:
            here = [r for r in rows if r["setting"] == spec.setting]
            rankers = ", ".join(dict.fromkeys(r["ranker"] for r in here))
            raise PrimaryError(f"--primary: {part} {name[:60]!r} names no row of the {spec.setting} setting (rankers: "
                               f"{rankers}; or a full row label from the report's table)")
    pairs = _pairs(found["A"], found["B"])
    if not pairs:
        raise PrimaryError(f"--primary: A {spec.a[:60]!r} and B {spec.b[:60]!r} share no episode set in the "
                           f"{spec.setting} setting: nothing to pair")
    if len(pairs) > 1:
        part = "A" if len({id(x) for x, _ in pairs}) > 1 else "B"
        name = spec.a if part == "A" else spec.b
        many = "; ".join(f"{r['method']} ({r['set']})" for r in dict((id(r), r) for r in found[part]).values())
        raise PrimaryError(f"--primary: {part} {name[:60]!r} is ambiguous: it names {len(found[part])} rows of the "
                           f"{spec.setting} setting ({many[:300]}); give a full row label, or report one episode set")
    a_row, b_row = pairs[0]
    budget = min(a_row["budget"], b_row["budget"])
    if spec.k is not None and spec.k > budget:
        raise PrimaryError(f"--primary: METRIC {spec.metric} counts more movements than the budget ({budget})")
    return a_row, b_row


def _pairs(a_rows: list[dict[str, Any]], b_rows: list[dict[str, Any]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    return [(x, y) for x in a_rows for y in b_rows if x["set"] == y["set"] and x is not y]


def default_primary(rows: list[dict[str, Any]]) -> PrimarySpec | None:
    """The first of ``DEFAULT_PRIMARY`` whose rows share an episode set in the results."""
    for a, b, metric, setting in DEFAULT_PRIMARY:
        if _pairs(_named(rows, a, setting), _named(rows, b, setting)):
            return PrimarySpec(a, b, metric, setting)
    return None


def primary_comparison(rows: list[dict[str, Any]], spec: PrimarySpec | None) -> dict[str, Any] | None:
    """The primary comparison over the episodes both rows ran: each side's value, A − B with its paired interval,
    McNemar's exact p (SR, SR@K; unadjusted: the one confirmatory test) and the sentence the report says."""
    declared = spec is not None
    spec = spec or default_primary(rows)
    if spec is None:
        return None
    if declared:
        a_row, b_row = resolve_primary(spec, rows)
    else:  # the default takes the first pair of rows (first-seen order) in a set holding both
        a_row, b_row = _pairs(_named(rows, spec.a, spec.setting), _named(rows, spec.b, spec.setting))[0]
    pairs = pair_by_episode(a_row["_records"], b_row["_records"])

    def value(record: dict[str, Any]) -> float:
        if spec.metric == "SPL":
            return float(record["spl"])
        return 1.0 if (record["success"] if spec.k is None else success_at(record, spec.k)) else 0.0

    a_values, b_values = [value(x) for x, _ in pairs], [value(y) for _, y in pairs]
    delta, low, high = paired_bootstrap(a_values, b_values)
    p = None if spec.metric == "SPL" else mcnemar_exact([v > 0 for v in a_values], [v > 0 for v in b_values])
    return {
        "spec": spec.text(), "declared": declared, "a": a_row["method"], "b": b_row["method"],
        "metric": spec.metric, "setting": spec.setting, "set": a_row["set"], "episodes": len(pairs),
        "a_value": _mean(a_values), "b_value": _mean(b_values), "delta": delta, "ci": [low, high],
        "mcnemar_p": p, "excludes_zero": low > 0 or high < 0,
        "only_a": sum(1 for x, y in zip(a_values, b_values, strict=True) if x > 0 and not y > 0),
        "only_b": sum(1 for x, y in zip(a_values, b_values, strict=True) if y > 0 and not x > 0),
        "sentence": verdict(a_row["method"], b_row["method"], delta, (low, high), f"{spec.metric}, {spec.setting}"),
    }


def _is_primary(primary: dict[str, Any] | None, row: dict[str, Any], other: str, metric: str) -> bool:
    return primary is not None and primary["metric"] == metric and (row["set"], row["setting"]) == (
        primary["set"], primary["setting"]) and {row["method"], other} == {primary["a"], primary["b"]}


def add_holm_families(rows: list[dict[str, Any]], primary: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Holm-adjust the exploratory McNemar p-values per family (``FAMILY_RULE``): each comparison gains
    ``holm_p`` (None for the primary comparison, which is not exploratory) and ``family``; the families, listed."""
    families = []
    for set_name, setting in _sets(rows):
        for metric, kind in (("SR", "full"), ("SR@1", "at_1")):
            members = []
            for row in (r for r in rows if (r["set"], r["setting"]) == (set_name, setting)):
                for comparison in row["comparisons"].values():
                    entry = comparison[kind]
                    if _is_primary(primary, row, comparison["method"], metric):
                        entry["holm_p"], entry["family"] = None, None
                    else:
                        members.append((f"{row['method']} − {comparison['method']}", entry))
            if not members:
                continue
            name = f"{set_name} | {setting} | {metric}"
            for (_, entry), adjusted in zip(members, holm([e["mcnemar_p"] for _, e in members]), strict=True):
                entry["holm_p"], entry["family"] = adjusted, name
            families.append({"family": name, "set": set_name, "setting": setting, "metric": metric,
                             "size": len(members), "comparisons": [label for label, _ in members], "rule": FAMILY_RULE})
    return families


def _add_timing(row: dict[str, Any], timings: list[dict[str, Any]]) -> None:
    if not timings:
        return
    row["seconds_per_episode"] = _mean([t["seconds"] for t in timings])
    row["stage_seconds"] = mean_stage_seconds(timings)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else 0.0


def _ci(value: float, interval: tuple[float, float] | list[float], digits: int = 4) -> str:
    return f"{value:.{digits}f} [{interval[0]:.3f}, {interval[1]:.3f}]"


def _delta(value: float, interval: tuple[float, float] | list[float]) -> str:
    return f"{value:+.3f} [{interval[0]:+.3f}, {interval[1]:+.3f}]"


def _p(value: float) -> str:
    return f"{value:.4f}" if value >= 1e-4 else "<0.0001"


def _sets(rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    return list(dict.fromkeys((r["set"], r["setting"]) for r in rows))


def markdown(rows: list[dict[str, Any]], source: str, primary: dict[str, Any] | None = None,
             families: list[dict[str, Any]] | None = None) -> str:
    lines = [
        "# HSG-ON benchmark report",
        "",
        f"Results: `{source}`. Oracle perception (simulator masks, parent receptacles as workspace names) in the",
        "offline iTHOR world; the paper's numbers (full perception: YOLOv8, GPT-4o, LangSAM, BLIP, in AI2-THOR)",
        "are a **different experiment**, printed beside ours for orientation only, never as a reproduction.",
        f"References: `oracle`, *{RANKER_LABELS['oracle']}*, is the {REFERENCE_KINDS['oracle']}: the true",
        "distance is the evaluator's ground truth, which no method has, and a ranker can beat it. `random`,",
        f"*{RANKER_LABELS['random']}*, is the {REFERENCE_KINDS['random']}: a seeded random order.",
        "The rules behind every number are in docs/protocol.md.",
        "",
        _primary_header(primary),
        "",
    ]
    lines += _primary_section(primary)
    lines += _headroom_section(rows)
    lines += _main_table(rows)
    lines += _comparison_section(rows, families or [])
    lines += _by_step_section(rows)
    lines += _findings_section(rows)
    lines += _paper_section()
    lines += _category_section(rows)
    lines += _timing_section(rows)
    lines += ["", f"SR/SPL intervals: 95 % percentile bootstrap of the mean, {BOOTSTRAP_SAMPLES} resamples, seed "
              f"{BOOTSTRAP_SEED}. Paired intervals resample episodes with both methods' outcomes together (same "
              "count and seed); McNemar's p is exact (binomial) and two-sided; exploratory p-values are Holm-adjusted "
              "per family.", ""]
    return "\n".join(lines)


def _primary_header(primary: dict[str, Any] | None) -> str:
    if primary is None:
        return ("**Primary comparison: none.** No `--primary` was given and the results hold no semantic and random "
                "rows of one episode set to compare by default; every comparison below is exploratory.")
    how = ("declared with `--primary " + primary["spec"] + "`" if primary["declared"] else
           f"the default, `{primary['spec']}` (no `--primary A:B:METRIC:SETTING` was given: semantic against "
           "chance at SR, unconstrained where it ran, else constrained)")
    return (f"**Primary comparison**: {primary['a']} − {primary['b']} at {primary['metric']}, {primary['setting']}, "
            f"on {primary['set']}; {how}. It is the only comparison this report draws a conclusion from; every other "
            "interval and p-value is exploratory.")


def _primary_section(primary: dict[str, Any] | None) -> list[str]:
    if primary is None:
        return []
    p = "— (SPL: no McNemar test)" if primary["mcnemar_p"] is None else _p(primary["mcnemar_p"])
    return ["## Primary comparison", "",
            "| A | B | metric | setting | paired episodes | A | B | A − B [paired 95% CI] | only A | only B "
            "| McNemar p (exact, unadjusted) |",
            "|---|---|---|---|---:|---:|---:|---|---:|---:|---:|",
            f"| {primary['a']} | {primary['b']} | {primary['metric']} | {primary['setting']} | {primary['episodes']} | "
            f"{primary['a_value']:.4f} | {primary['b_value']:.4f} | {_delta(primary['delta'], primary['ci'])} | "
            f"{primary['only_a']} | {primary['only_b']} | {p} |", "", primary["sentence"], ""]


def _headroom_section(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["## References and headroom (oracle reference − chance reference, paired over the same episodes)", "",
             "Exploratory. A negative headroom means random beat the oracle reference on those episodes: the oracle "
             "ranks only the agent's candidates by distance and is no optimum.", "",
             "| set | setting | episodes | oracle SR | random SR | headroom SR | headroom SPL | headroom SR@1 |",
             "|---|---|---:|---:|---:|---|---|---|"]
    for set_name, setting in _sets(rows):
        pairs = reference_pairs(rows, set_name, setting)
        if not pairs:
            lines.append(f"| {set_name} | {setting} | — | — | — | not measured: run the oracle and random references "
                         "(the default `--rankers`) | | |")
        for oracle, random_row, tag in pairs:
            full, first = oracle["comparisons"]["random"]["full"], oracle["comparisons"]["random"]["at_1"]
            lines.append(f"| {set_name} | {setting}{tag} | {full['episodes']} | {oracle['sr']:.4f} | "
                         f"{random_row['sr']:.4f} | {_delta(full['delta_sr'], full['sr_ci'])} | "
                         f"{_delta(full['delta_spl'], full['spl_ci'])} | {_delta(first['delta_sr'], first['sr_ci'])} |")
    return lines + [""]


def reference_pairs(rows: list[dict[str, Any]], set_name: str,
                    setting: str) -> list[tuple[dict[str, Any], dict[str, Any], str]]:
    """(oracle row, the random row it was paired with, its configuration tag) for every oracle configuration of a
    set and setting; the tag (" [radius rule]", " [config ...]") only where there are several."""
    oracles = [r for r in rows if (r["set"], r["setting"], r["ranker"]) == (set_name, setting, "oracle")
               and "random" in r["comparisons"]]
    pairs = []
    for oracle in oracles:
        random_row = next(r for r in rows if r["method"] == oracle["comparisons"]["random"]["method"]
                          and (r["set"], r["setting"]) == (set_name, setting))
        tag = f" {oracle['method'][len(oracle['base_method']):].strip()}" if len(oracles) > 1 else ""
        pairs.append((oracle, random_row, tag))
    return pairs


def _main_table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["## SR and SPL (the shape of the paper's Table 3)", "",
             "| method | setting | episodes | SR [95% CI] | SPL [95% CI] | SR@1 [95% CI] | paper SR | paper SPL "
             "| steps | path m | fallbacks |",
             "|---|---|---:|---|---|---|---:|---:|---:|---:|---:|"]
    for set_name in dict.fromkeys(r["set"] for r in rows):
        lines.append(f"| **set: {set_name}** | | | | | | | | | | |")
        for r in (r for r in rows if r["set"] == set_name):
            paper_sr = f"{r['paper_sr']:.4f}" if r["paper_sr"] is not None else "—"
            paper_spl = f"{r['paper_spl']:.4f}" if r["paper_spl"] is not None else "—"
            lines.append(
                f"| {r['method']} | {r['setting']} | {r['episodes']} | {_ci(r['sr'], r['sr_ci'])} "
                f"| {_ci(r['spl'], r['spl_ci'])} | {_ci(r['sr_at_k'][0], r['sr_at_1_ci'])} | {paper_sr} | {paper_spl} "
                f"| {r['mean_steps']:.2f} | {r['mean_path_m']:.2f} | {r['fallbacks']} |"
            )
    baselines = ", ".join(f"{k} {v:.4f}" for k, v in PAPER_BASELINES_CONSTRAINED_SR.items())
    return lines + ["", "Paper columns: the paper's number for the same method only (its LLM rows are GPT-4o's; a local "
                    f"model's row shows —). Paper's other constrained-setting baselines (SR): {baselines}.", ""]


def _comparison_section(rows: list[dict[str, Any]], families: list[dict[str, Any]]) -> list[str]:
    lines = ["## Exploratory paired comparisons (method − reference, same episodes)", "",
             "Exploratory: no conclusion is drawn from these. McNemar p raw and Holm-adjusted within its family "
             f"({FAMILY_RULE}); the primary comparison's own cell says *primary*.", "",
             "| method | setting | vs | paired episodes | ΔSR [95% CI] | McNemar p | Holm p | ΔSPL [95% CI] "
             "| ΔSR@1 [95% CI] | McNemar p (SR@1) | Holm p (SR@1) |",
             "|---|---|---|---:|---|---:|---:|---|---|---:|---:|"]
    for r in rows:
        for comparison in r["comparisons"].values():
            full, first = comparison["full"], comparison["at_1"]
            lines.append(f"| {r['method']} | {r['setting']} | {comparison['method']} | {full['episodes']} | "
                         f"{_delta(full['delta_sr'], full['sr_ci'])} | {_p(full['mcnemar_p'])} | {_holm(full)} | "
                         f"{_delta(full['delta_spl'], full['spl_ci'])} | {_delta(first['delta_sr'], first['sr_ci'])} | "
                         f"{_p(first['mcnemar_p'])} | {_holm(first)} |")
    if families:
        lines += ["", "Holm families: " + "; ".join(f"{f['family']} ({f['size']} comparisons)" for f in families) + "."]
    return lines + [""]


def _holm(entry: dict[str, Any]) -> str:
    if "holm_p" not in entry:
        return "—"
    return "primary" if entry["holm_p"] is None else _p(entry["holm_p"])


def _by_step_section(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["## Success by step (SR@k, SPL@k: only the first k movements count)", "",
             "SR@1 is the first choice's success, the figure that measures ranking; SR at the full budget is the "
             "paper's number. Curves: `report_by_step.png`.", ""]
    for set_name, setting in _sets(rows):
        group = [r for r in rows if (r["set"], r["setting"]) == (set_name, setting)]
        budget = max(r["budget"] for r in group)
        ks = range(1, budget + 1)
        for metric, key in (("SR", "sr_at_k"), ("SPL", "spl_at_k")):
            lines += [f"**{metric}@k, {set_name}, {setting}**", "",
                      "| method | " + " | ".join(f"{metric}@{k}" for k in ks) + " |",
                      "|---|" + "---:|" * budget]
            for r in group:
                values = r[key] + [r[key][-1]] * (budget - len(r[key]))
                lines.append(f"| {r['method']} | " + " | ".join(f"{v:.4f}" for v in values) + " |")
            lines.append("")
    return lines


def findings(rows: list[dict[str, Any]]) -> list[str]:
    """What the numbers show, in sentences: headroom, each method against random and semantic (exploratory: no
    sentence here says one method beats another; only the primary comparison does)."""
    sentences = []
    for set_name, setting in _sets(rows):
        pairs = reference_pairs(rows, set_name, setting)
        for oracle, _, tag in pairs:
            where = f"On {set_name}, {setting}{tag}:"
            full, first = oracle["comparisons"]["random"]["full"], oracle["comparisons"]["random"]["at_1"]
            sentences.append(
                f"{where} headroom (oracle reference − chance reference) {full['delta_sr']:+.3f} SR (paired 95 % "
                f"interval [{full['sr_ci'][0]:+.3f}, {full['sr_ci'][1]:+.3f}]) and {first['delta_sr']:+.3f} at "
                f"first-choice success SR@1 [{first['sr_ci'][0]:+.3f}, {first['sr_ci'][1]:+.3f}]."
                + (" At the full budget these episodes do not tell the oracle reference from chance."
                   if full["sr_ci"][0] <= 0 <= full["sr_ci"][1] else "")
                + (" Random scored above the oracle reference here: the oracle is a reference, not an optimum."
                   if full["delta_sr"] < 0 or first["delta_sr"] < 0 else ""))
        if not pairs:
            sentences.append(f"On {set_name}, {setting}: no headroom is measured (the oracle or random reference did not "
                             "run).")
        for r in rows:
            if (r["set"], r["setting"]) != (set_name, setting) or r["reference"]:
                continue
            versus = r["comparisons"].get("random", {}).get("method")
            random_row = next((x for x in rows if x["method"] == versus and (x["set"], x["setting"]) == (
                set_name, setting)), None)
            sentences += _method_sentences(r, random_row)
    return sentences


def _method_sentences(row: dict[str, Any], random_row: dict[str, Any] | None) -> list[str]:
    """One finding per method: where its SR lies against random's interval and its exploratory paired differences
    (no verdict: a report concludes only from its primary comparison)."""
    name = row["method"]
    out: list[str] = []
    if random_row is not None:
        low, high = random_row["sr_ci"]
        inside = low <= row["sr"] <= high
        out.append(f"{name}: SR {row['sr']:.3f} lies {'inside' if inside else 'outside'} random's 95 % interval "
                   f"[{low:.3f}, {high:.3f}].")
    for comparison in row["comparisons"].values():
        full, first = comparison["full"], comparison["at_1"]
        out.append(f"Exploratory, {name} − {comparison['method']}: SR {_delta(full['delta_sr'], full['sr_ci'])} "
                   f"(Holm p {_holm(full)}), SR@1 {_delta(first['delta_sr'], first['sr_ci'])} (Holm p {_holm(first)}).")
    return [" ".join(out)] if out else []


def _findings_section(rows: list[dict[str, Any]]) -> list[str]:
    return ["## What the numbers show", "", *(f"- {s}" for s in findings(rows)), ""]


def _paper_section() -> list[str]:
    lines = ["## The paper's Table 3 (a different experiment: full perception, GPT-4o, AI2-THOR)", "",
             "| paper's method | setting | SR | SPL |", "|---|---|---:|---:|"]
    names = {"llm": "HSG-ON-LLM (GPT-4o, paper)", "semantic": "HSG-ON-semantic (paper)",
             "nonhier": "Non-hierarchical (paper)"}
    for (ranker, setting), (sr, spl) in PAPER_TABLE3.items():
        lines.append(f"| {names[ranker]} | {setting} | {sr:.4f} | {spl:.4f} |")
    for name, sr in PAPER_BASELINES_CONSTRAINED_SR.items():
        lines.append(f"| {name} (paper) | constrained | {sr:.4f} | — |")
    return lines + [""]


def _category_section(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["## Small/movable vs large/stationary (the shape of Tables 4-5)", "",
             "| method | setting | small n | small SR | small SPL | large n | large SR | large SPL |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['setting']} | {r['small/movable n']} | {r['small/movable sr']:.4f} | "
            f"{r['small/movable spl']:.4f} | {r['large/stationary n']} | {r['large/stationary sr']:.4f} | "
            f"{r['large/stationary spl']:.4f} |"
        )
    return lines


def _timing_section(rows: list[dict[str, Any]]) -> list[str]:
    timed = [r for r in rows if "seconds_per_episode" in r]
    if not timed:
        return []
    stages = sorted({s for r in timed for s in r["stage_seconds"]})
    lines = ["", "## Time per episode (wall clock, this machine)", "",
             "| method | setting | s/episode | " + " | ".join(f"{s} s" for s in stages) + " |",
             "|---|---|---:|" + "---:|" * len(stages)]
    for r in timed:
        cells = " | ".join(f"{r['stage_seconds'].get(s, 0.0):.4f}" for s in stages)
        lines.append(f"| {r['method']} | {r['setting']} | {r['seconds_per_episode']:.3f} | {cells} |")
    return lines


CSV_FIELDS = ("method", "ranker", "setting", "set", "reference", "episodes", "sr", "sr_lo", "sr_hi", "spl", "spl_lo",
              "spl_hi", "sr_at_1", "sr_at_1_lo", "sr_at_1_hi", "delta_sr_vs_random", "delta_sr_vs_random_lo",
              "delta_sr_vs_random_hi", "mcnemar_p_vs_random", "mean_steps", "mean_path_m", "fallbacks", "paper_sr",
              "paper_spl", "seconds_per_episode")


def to_csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        flat = {**r, "sr_lo": r["sr_ci"][0], "sr_hi": r["sr_ci"][1], "spl_lo": r["spl_ci"][0], "spl_hi": r["spl_ci"][1],
                "sr_at_1": r["sr_at_k"][0], "sr_at_1_lo": r["sr_at_1_ci"][0], "sr_at_1_hi": r["sr_at_1_ci"][1],
                "reference": r["reference"] or ""}
        versus = r["comparisons"].get("random", {}).get("full")
        if versus:
            flat.update(delta_sr_vs_random=versus["delta_sr"], delta_sr_vs_random_lo=versus["sr_ci"][0],
                        delta_sr_vs_random_hi=versus["sr_ci"][1], mcnemar_p_vs_random=versus["mcnemar_p"])
        writer.writerow({k: flat.get(k, "") for k in CSV_FIELDS})
    return buffer.getvalue()


def _short_name(row: dict[str, Any]) -> str:
    return f"{row['ranker']} (ref)" if row["reference"] else row["ranker"]


def bar_chart(rows: list[dict[str, Any]]) -> Image.Image:
    """SR and SPL bars per method, one panel per set and setting; the paper's values as black ticks."""
    panels = _sets(rows)
    width, panel_h, bar_w = 120 + 90 * max(len(_panel(rows, p)) for p in panels), 260, 28
    image = Image.new("RGB", (width, 40 + panel_h * len(panels)), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 8), "SR (blue) and SPL (orange); black tick = paper (different experiment); "
              "(ref) = oracle or chance reference", fill="black")
    for p, panel in enumerate(panels):
        top, base = 40 + p * panel_h, 40 + p * panel_h + panel_h - 50
        scale = panel_h - 80
        draw.text((10, top), f"{panel[1]} ({panel[0]})", fill="black")
        _y_axis(draw, 60, base, scale, width - 10)
        for k, r in enumerate(_panel(rows, panel)):
            x = 70 + 90 * k
            for j, (key, colour) in enumerate((("sr", (60, 110, 200)), ("spl", (235, 140, 40)))):
                height = r[key] * scale
                draw.rectangle([x + j * bar_w, base - height, x + j * bar_w + bar_w - 4, base], fill=colour)
                paper = r.get(f"paper_{key}")
                if paper is not None:
                    y = base - paper * scale
                    draw.line([x + j * bar_w - 2, y, x + j * bar_w + bar_w - 2, y], fill="black", width=3)
            draw.text((x, base + 5), _short_name(r), fill="black")
            draw.text((x, base - r["sr"] * scale - 14), f"{r['sr']:.2f}", fill=(60, 110, 200))
    return image


def _panel(rows: list[dict[str, Any]], panel: tuple[str, str]) -> list[dict[str, Any]]:
    return [r for r in rows if (r["set"], r["setting"]) == panel]


def _y_axis(draw: ImageDraw.ImageDraw, x: float, base: float, scale: float, right: float) -> None:
    draw.line([x, base, right, base], fill="black")
    draw.line([x, base, x, base - scale], fill="black")
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = base - tick * scale
        draw.line([x - 4, y, x, y], fill="black")
        draw.text((x - 30, y - 6), f"{tick:.2f}", fill="black")


# distinct colours for curves; the references are always black (oracle) and grey (random)
CURVE_COLOURS = ((60, 110, 200), (235, 140, 40), (40, 160, 80), (200, 50, 60), (140, 80, 190), (0, 170, 190),
                 (190, 150, 0), (230, 90, 170))
BOUND_COLOURS = {"oracle": (0, 0, 0), "random": (150, 150, 150)}


def curve_colours(rows: list[dict[str, Any]]) -> dict[str, tuple[int, int, int]]:
    """One colour per method label, the same in every panel."""
    colours: dict[str, tuple[int, int, int]] = {}
    others = 0
    for r in rows:
        if r["method"] in colours:
            continue
        if r["ranker"] in BOUND_COLOURS:
            colours[r["method"]] = BOUND_COLOURS[r["ranker"]]
        else:
            colours[r["method"]] = CURVE_COLOURS[others % len(CURVE_COLOURS)]
            others += 1
    return colours


def by_step_chart(rows: list[dict[str, Any]]) -> Image.Image:
    """SR@k (left) and SPL@k (right) against k, one curve per method, one row of panels per set and setting."""
    panels = _sets(rows)
    colours = curve_colours(rows)
    plot_w, plot_h, legend_h = 360, 220, 18 * len(colours) + 16
    image = Image.new("RGB", (2 * (plot_w + 90) + 20, 40 + legend_h + len(panels) * (plot_h + 70)), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 8), "Success by step: SR@k and SPL@k (only the first k movements count); "
              "black = oracle reference, grey = random (chance reference)", fill="black")
    for i, (method, colour) in enumerate(colours.items()):
        y = 30 + 18 * i
        draw.line([14, y + 6, 44, y + 6], fill=colour, width=3)
        draw.text((50, y), method, fill="black")
    for p, panel in enumerate(panels):
        group = _panel(rows, panel)
        budget = max(r["budget"] for r in group)
        top = 40 + legend_h + p * (plot_h + 70)
        for c, (metric, key) in enumerate((("SR@k", "sr_at_k"), ("SPL@k", "spl_at_k"))):
            left = 60 + c * (plot_w + 90)
            base = top + 20 + plot_h
            draw.text((left, top), f"{metric}, {panel[1]} ({panel[0]})", fill="black")
            _y_axis(draw, left, base, plot_h, left + plot_w)
            step = plot_w / max(1, budget - 1) if budget > 1 else 0.0
            for k in range(budget):
                draw.text((left + k * step - 3, base + 5), str(k + 1), fill="black")
            draw.text((left + plot_w / 2 - 10, base + 20), "k (movements)", fill="black")
            for r in group:
                values = r[key] + [r[key][-1]] * (budget - len(r[key]))
                points = [(left + k * step, base - v * plot_h) for k, v in enumerate(values)]
                if len(points) > 1:
                    draw.line(points, fill=colours[r["method"]], width=3)
                for x, y in points:
                    draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colours[r["method"]])
    return image


def read_many(paths: list[Path]) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """Records and timings of several results files (each needs its header line and every field a report reads).

    A job key (episode, setting, ranker and the digest of the job's whole configuration) in two files is one
    measurement: two runs that differ only where a job doesn't look (``--room-weight`` and the random ranker)
    both hold its identical record, and the report counts it once. The same key with a different outcome is
    refused: a deterministic job can't have two results, so one of the files was edited or mixed.

    Each record gains ``episode_set`` (its scene file) and ``max_steps`` (its movement budget) from its own
    configuration or its file's header, when either says."""
    records: list[dict[str, Any]] = []
    timings: dict[str, dict[str, Any]] = {}
    first: dict[str, tuple[Path, dict[str, Any]]] = {}
    given: dict[tuple[int, int], Path] = {}
    for path in paths:
        try:
            info = path.stat()
        except OSError:
            info = None  # read_results_file names what is wrong with it
        if info is not None and (info.st_dev, info.st_ino) in given:
            raise ResultsFileError(f"{path} is given twice (also as {given[(info.st_dev, info.st_ino)]}): a report would "
                                   "count it twice; give each results file once")
        if info is not None:
            given[(info.st_dev, info.st_ino)] = path
        header, found = read_results_file(path, for_report=True)
        shared = (header or {}).get("header") or {}
        for record in found:
            if record["job"] in first:
                earlier, kept = first[record["job"]]
                if _outcome(kept) != _outcome(record):
                    raise ResultsFileError(f"job {record['job']!r} is in both {earlier} and {path} with different "
                                           "results: a job with one configuration has one result; give each result once")
                continue  # the same measurement in two files: counted once
            first[record["job"]] = (path, record)
            records.append(_with_run_facts(record, shared))
        timings.update(read_timing_file(path))
    return records, timings


def _outcome(record: dict[str, Any]) -> dict[str, Any]:
    """A record less its ``config``: the part of its configuration its file's header doesn't hold, which differs
    between two files that split the same configuration differently (the digest in the key is of the whole)."""
    return {key: value for key, value in record.items() if key != "config"}


def _with_run_facts(record: dict[str, Any], header: dict[str, Any]) -> dict[str, Any]:
    own = record.get("config") or {}

    def fact(*keys: str) -> Any:
        for source in (own, header):
            value: Any = source
            for key in keys:
                value = value.get(key) if isinstance(value, dict) else None
            if value is not None:
                return value
        return None

    scenes = fact("config", "environment", "scenes")
    if scenes == "<built-in>":  # the package's own scene files: name them
        files = [f.get("file") for f in fact("scenes", "files") or [] if isinstance(f, dict)]
        scenes = f"built-in scenes ({', '.join(map(str, files))})" if files else "built-in scenes"
    extra = {"episode_set": record.get("episode_set") or scenes,
             "max_steps": record.get("max_steps") or fact("config", "protocol", "max_steps"),
             "constrained_rule": record.get("constrained_rule") or fact("config", "protocol", "constrained_rule")}
    return {**record, **{k: v for k, v in extra.items() if v is not None}}


def write_report(results: Path | list[Path], out_dir: Path, primary: PrimarySpec | str | None = None) -> dict[str, Path]:
    """The report files; ``primary`` (``--primary``) is checked against the results before anything is written."""
    paths_in = [results] if isinstance(results, Path) else list(results)
    spec = parse_primary(primary) if isinstance(primary, str) else primary
    records, timings = read_many(paths_in)
    if not records:
        raise ResultsFileError(f"{', '.join(map(str, paths_in))}: holds no results yet (run `hsgon benchmark run` first)")
    analysis = analyse(records, timings, spec)
    rows = analysis.rows
    results = paths_in[0] if len(paths_in) == 1 else Path(", ".join(p.name for p in paths_in))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / "report.md", "csv": out_dir / "report.csv", "json": out_dir / "report.json",
             "chart": out_dir / "report.png", "by_step": out_dir / "report_by_step.png"}
    write_atomic(paths["markdown"], markdown(rows, results.name, analysis.primary, analysis.families))
    write_atomic(paths["csv"], to_csv(rows))
    report = {"primary": analysis.primary, "holm_families": analysis.families, "rows": rows}
    write_atomic(paths["json"], json.dumps(report, indent=2, sort_keys=True) + "\n")
    for name, chart in (("chart", bar_chart(rows)), ("by_step", by_step_chart(rows))):
        with replacing(paths[name]) as temporary:
            chart.save(temporary, format="PNG")
    return paths
