"""The install locks (locks/, made by tools/lock) and install.sh's command line.

Each profile's lock must parse as a hash-pinned requirements file and pin every requirement of every extra of
the profile (pyproject.toml, self-references expanded) with a version its range allows; local's versions must
be the test lock's. install.sh must refuse an unknown profile or option with exit 2, before it touches a venv.
"""

from __future__ import annotations

import os
import re
import subprocess
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCKS = ROOT / "locks"
# The platform the locks are made for (tools/lock: --python-version 3.11 --python-platform x86_64 Linux)
TARGET = {"python_version": "3.11", "python_full_version": "3.11.7", "sys_platform": "linux",
          "platform_system": "Linux", "platform_machine": "x86_64", "os_name": "posix",
          "implementation_name": "cpython", "platform_python_implementation": "CPython"}
BUILT_APART = {"llama-cpp-python"}  # hashed in locks/llama-cpp-python.txt, built by install.sh with its flags
HASH = re.compile(r"^--hash=sha256:[0-9a-f]{64}$")


def profiles() -> dict[str, tuple[list[str], str]]:
    out = {}
    for line in (LOCKS / "profiles").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, extras, models = line.split()
            out[name] = (extras.split(","), models)
    return out


def parse_lock(path: Path) -> dict[str, tuple[str, list[str]]]:
    """name -> (version, hashes); every entry must be ``name==version`` with sha256 hashes and nothing else."""
    pins: dict[str, tuple[str, list[str]]] = {}
    text = path.read_text().replace("\\\n", " ")
    for line in text.splitlines():
        line = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
        if not line:
            continue
        first, *options = line.split()
        req = Requirement(first)
        assert not req.marker and not req.extras, f"{path.name}: {line[:80]}"
        (spec,) = req.specifier
        assert spec.operator == "==", f"{path.name}: {first} is not pinned"
        assert options and all(HASH.match(o) for o in options), f"{path.name}: {first} has no sha256 hashes"
        name = canonicalize_name(req.name)
        assert name not in pins, f"{path.name}: {name} twice"
        pins[name] = (spec.version, [o.split(":", 1)[1] for o in options])
    assert pins, f"{path.name} pins nothing"
    return pins


def requirements(extras: list[str]) -> list[Requirement]:
    """pyproject.toml's dependencies plus those of the extras, self-references (hsgon-local[...]) expanded."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    optional = project["optional-dependencies"]
    out = [Requirement(r) for r in project["dependencies"]]
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        assert extra in optional, f"locks/profiles names extra {extra!r}, which pyproject.toml lacks"
        seen.add(extra)
        for text in optional[extra]:
            req = Requirement(text)
            if canonicalize_name(req.name) == "hsgon-local":
                todo.extend(req.extras)
            else:
                out.append(req)
    return [r for r in out if r.marker is None or r.marker.evaluate(TARGET)]


def test_every_profile_of_install_sh_has_its_locks():
    script = (ROOT / "install.sh").read_text()
    assert sorted(profiles()) == ["demo", "local", "test"]
    assert "    demo|local|test) " in script  # the profiles install.sh accepts are locks/profiles'
    for profile, (_extras, models) in profiles().items():
        for name in (f"{profile}.txt", f"{models}.txt", f"{models}.in"):
            assert (LOCKS / name).is_file(), f"{profile}: locks/{name} is missing (run tools/lock)"
    for name in ("pip.txt", "llama-cpp-python.txt"):
        assert (LOCKS / name).is_file()


@pytest.mark.parametrize("profile", ["demo", "local", "test"])
def test_the_lock_pins_every_requirement_of_the_profile(profile):
    extras, _models = profiles()[profile]
    lock = parse_lock(LOCKS / f"{profile}.txt")
    apart = parse_lock(LOCKS / "llama-cpp-python.txt")
    for req in requirements(extras):
        name = canonicalize_name(req.name)
        where = apart if name in BUILT_APART else lock
        assert name in where, f"{profile}: {req} is not in the lock (run tools/lock --keep)"
        assert req.specifier.contains(where[name][0], prereleases=True), (
            f"{profile}: the lock has {name}=={where[name][0]}, outside {req} (run tools/lock --keep)")
    assert not BUILT_APART & set(lock), "llama-cpp-python is built apart: it must not be in the profile's lock"


def test_local_installs_only_versions_the_test_suite_ran_with():
    test, local = parse_lock(LOCKS / "test.txt"), parse_lock(LOCKS / "local.txt")
    assert not set(local) - set(test)
    assert {n: v for n, (v, _) in local.items()} == {n: test[n][0] for n in local}


def test_the_demo_takes_tokenizers_1_x_and_the_test_profile_0_2x():
    # what .ci/run's MiniLM check compares: embeddings under both tokenizers APIs
    assert parse_lock(LOCKS / "demo.txt")["tokenizers"][0].startswith("1.")
    assert parse_lock(LOCKS / "test.txt")["tokenizers"][0].startswith("0.")


def test_model_and_tool_locks_pin_their_inputs():
    for models in {m for _, m in profiles().values()} | {"llama-cpp-python"}:
        wanted: dict[str, str] = {}
        stack = [LOCKS / f"{models}.in"]
        while stack:
            for line in stack.pop().read_text().splitlines():
                line = line.split("#", 1)[0].strip()
                if line.startswith("-r "):
                    stack.append(LOCKS / line[3:].strip())
                elif line:
                    req = Requirement(line)
                    wanted[canonicalize_name(req.name)] = next(iter(req.specifier)).version
        locked = parse_lock(LOCKS / f"{models}.txt")
        assert {n: v for n, (v, _) in locked.items()} == wanted, models
    assert set(parse_lock(LOCKS / "pip.txt")) == {"pip"}
    assert parse_lock(LOCKS / "llama-cpp-python.txt")["llama-cpp-python"][0] == "0.3.36"  # install.sh's pin too
    assert "llama-cpp-python==0.3.36" in (ROOT / "install.sh").read_text()


@pytest.mark.parametrize("args, env", [
    (["bogus"], {}),
    (["--bogus"], {}),
    (["demo", "test"], {}),
    (["--upgrade", "nightly"], {}),
    (["demo"], {"HSGON_UPGRADE": "yes"}),
])
def test_install_sh_refuses_an_unknown_profile_or_option(tmp_path, args, env):
    venv = tmp_path / "venv"
    done = subprocess.run(["bash", str(ROOT / "install.sh"), *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "HSGON_VENV": str(venv), **env})
    assert done.returncode == 2, done.stderr
    assert "usage: " in done.stderr and "[--upgrade] [demo|local|test]" in done.stderr
    assert not venv.exists()  # refused before anything was made


def test_install_sh_help():
    done = subprocess.run(["bash", str(ROOT / "install.sh"), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--upgrade" in done.stdout and "locks/" in done.stdout
