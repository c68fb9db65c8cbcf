"""Every committed report can be rebuilt by one command (benchmarks/regenerate.sh, issue 25 item 3), and no report or
doc names a folder of the machine it ran on (item 6).

- Every file under benchmarks/reports/ belongs to an entry of the script's table; each entry's files exist; an
  `episodes` entry has its committed results files and its report command, a `measured` one its rerun command.
- Each page names its regenerate command (an `episodes` report's folder in its README.md); a `measured` page also
  says the machine's load (timings differ run to run, so they carry command and load instead of being compared).
- An `episodes` report rebuilt from its committed results by the script equals the committed files byte for byte
  (the report command is deterministic), and the comparison does fail on a report whose tables differ.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "regenerate.sh"
REPORTS = ROOT / "benchmarks" / "reports"
KINDS = ("episodes", "measured")
# A folder of the machine: a temporary folder, a checkout's or a home's absolute location.
MACHINE_PATH = re.compile(r"(?<![\w.])/(tmp|work|home|root|Users|var/folders)/")


def _table() -> dict[str, dict[str, Any]]:
    text = subprocess.run(["bash", str(SCRIPT), "--table"], check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return tomllib.loads(text)


TABLE = _table()
EPISODE_REPORTS = sorted(name for name, entry in TABLE.items() if entry["kind"] == "episodes")


def _as_list(value: str | list[str] | None) -> list[str]:
    return [value] if isinstance(value, str) else list(value or [])


def _covered(relative: str) -> bool:
    for entry in TABLE.values():
        for path in [entry["path"], *_as_list(entry.get("also")), *_as_list(entry.get("results"))]:
            if relative == path or relative.startswith(path.rstrip("/") + "/"):
                return True
    return False


def test_every_committed_report_file_has_an_entry() -> None:
    tracked = subprocess.run(["git", "ls-files", "benchmarks/reports"], check=True, capture_output=True, text=True,
                             cwd=ROOT).stdout.split()
    untracked = [str(p.relative_to(ROOT)) for p in REPORTS.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    missing = sorted(f for f in set(tracked) | set(untracked) if not _covered(f))
    assert not missing, f"files under benchmarks/reports/ no entry of benchmarks/regenerate.sh covers: {missing}"


@pytest.mark.parametrize("name", sorted(TABLE))
def test_an_entry_holds_its_results_or_its_command(name: str) -> None:
    entry = TABLE[name]
    assert entry["kind"] in KINDS, f"{name}: kind {entry['kind']!r}"
    assert (ROOT / entry["path"]).exists(), f"{name}: {entry['path']} is not committed"
    for path in _as_list(entry.get("also")) + _as_list(entry.get("results")):
        assert (ROOT / path).is_file(), f"{name}: {path} is not committed"
    assert entry.get("rerun", "").strip(), f"{name}: no rerun command"
    if entry["kind"] == "episodes":
        assert _as_list(entry.get("results")), f"{name}: an episodes report needs its committed results files"
        assert "hsgon benchmark report $RESULTS" in entry.get("report", ""), f"{name}: no report command"
    for command in (entry.get("rerun", ""), entry.get("report", "")):
        assert not MACHINE_PATH.search(command), f"{name}: a command names a folder of the machine: {command}"


@pytest.mark.parametrize("name", sorted(TABLE))
def test_a_page_names_its_command(name: str) -> None:
    entry = TABLE[name]
    page = ROOT / entry["path"]
    page = page / "README.md" if page.is_dir() else page
    assert page.is_file(), f"{name}: {page.relative_to(ROOT)} should say how it was made"
    text = page.read_text()
    assert f"benchmarks/regenerate.sh {name}" in text, f"{page.relative_to(ROOT)} does not name its command"
    if entry["kind"] == "measured":
        assert "load" in text.lower(), f"{page.relative_to(ROOT)}: a measurement should say the machine's load"


def differences(committed: Path, rebuilt: Path) -> list[str]:
    """The files of a rebuilt report that differ from (or are missing beside) the committed ones, with the first line
    that differs."""
    found = []
    for new in sorted(p for p in rebuilt.iterdir() if p.is_file()):
        old = committed / new.name
        if not old.is_file():
            found.append(f"{new.name}: not committed")
        elif old.read_bytes() != new.read_bytes():
            if new.suffix in (".md", ".csv", ".json"):
                pairs = zip(old.read_text().splitlines(), new.read_text().splitlines(), strict=False)
                line = next((f"line {i}: {a[:100]!r} -> {b[:100]!r}" for i, (a, b) in enumerate(pairs, 1) if a != b),
                            "length differs")
            else:
                line = "bytes differ"
            found.append(f"{new.name}: {line}")
    return found


def _rebuild(name: str, out: Path) -> None:
    env = {**os.environ, "HSGON_VENV": str(Path(sys.executable).parent.parent)}
    done = subprocess.run(["bash", str(SCRIPT), name, "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                          env=env)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("name", EPISODE_REPORTS)
def test_an_episode_report_is_what_the_report_command_prints_from_its_results(name: str, tmp_path: Path) -> None:
    _rebuild(name, tmp_path)
    problems = differences(ROOT / TABLE[name]["path"], tmp_path)
    assert not problems, (f"{TABLE[name]['path']} is not what `benchmarks/regenerate.sh {name}` makes from its "
                          f"committed results: {problems}")


def test_the_comparison_fails_on_a_report_whose_tables_differ(tmp_path: Path) -> None:
    """A committed report with one table cell changed, against the report its results make (which the committed
    folder is, by the test above)."""
    name = "ithor_llm"
    committed = tmp_path / "committed"
    shutil.copytree(ROOT / TABLE[name]["path"], committed)
    report = committed / "report.md"
    lines = report.read_text().splitlines(keepends=True)
    row = next(i for i, line in enumerate(lines) if line.startswith("| ") and re.search(r"\| 0\.\d{4} ", line))
    lines[row] = re.sub(r"\| 0\.(\d{4}) ", lambda m: f"| 0.{(int(m[1]) + 1) % 10000:04d} ", lines[row], count=1)
    report.write_text("".join(lines))
    problems = differences(committed, ROOT / TABLE[name]["path"])
    assert [p.split(":")[0] for p in problems] == ["report.md"]
    assert f"line {row + 1}:" in problems[0]


def test_the_script_refuses_what_it_cannot_do(tmp_path: Path) -> None:
    unknown = subprocess.run(["bash", str(SCRIPT), "no_such_report"], capture_output=True, text=True, cwd=ROOT)
    assert unknown.returncode != 0 and "no report 'no_such_report'" in unknown.stderr
    elsewhere = subprocess.run(["bash", str(SCRIPT), "graph_scaling", "--out", str(tmp_path)], capture_output=True,
                               text=True, cwd=ROOT)
    assert elsewhere.returncode == 2 and "--out is for episodes reports" in elsewhere.stderr


TEXT_SUFFIXES = {".md", ".json", ".csv", ".sh", ".toml", ".txt", ".py"}


def _published_files() -> list[Path]:
    """What a reader or a user runs from: the README, docs/, examples/, benchmarks/ (scripts, reports, episode files)."""
    listed = subprocess.run(["git", "ls-files", "README.md", "docs", "examples", "benchmarks"], check=True,
                            capture_output=True, text=True, cwd=ROOT).stdout.split()
    extra = [p for p in (ROOT / "benchmarks").rglob("*") if p.is_file() and str(p.relative_to(ROOT)) not in listed]
    return [ROOT / f for f in listed] + extra


def test_no_report_or_doc_names_a_folder_of_the_machine() -> None:
    found = []
    for path in _published_files():
        if path.suffix not in TEXT_SUFFIXES or not path.is_file() or path.stat().st_size > 5_000_000:
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not found, "paths of a machine (use paths relative to the repository, ../shared or an env var):\n" + \
        "\n".join(found)
