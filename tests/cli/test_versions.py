"""``hsgon --version``: hsgon's, Python's and the key packages' versions, the missing ones marked; the internal
error line says where to see them."""

from __future__ import annotations

import platform
from importlib.metadata import version

import pytest

from hsgon_local import cli
from hsgon_local.cli import versions


def run_version(capsys) -> dict[str, str]:
    with pytest.raises(SystemExit) as done:
        cli.main(["--version"])
    assert done.value.code == 0
    rows = [line.split(None, 1) for line in capsys.readouterr().out.splitlines()]
    return {name: value for name, value in rows}


def test_lists_what_is_installed_and_marks_what_is_not(capsys, monkeypatch):
    monkeypatch.setattr(versions, "KEY_PACKAGES", (*versions.KEY_PACKAGES, "hsgon-no-such-package"))
    shown = run_version(capsys)
    assert list(shown)[:3] == ["hsgon-local", "python", "numpy"]
    assert shown["python"].startswith(platform.python_version())
    assert shown["numpy"] == version("numpy") and shown["pillow"] == version("pillow")
    assert shown["hsgon-no-such-package"] == "not installed"
    for name in versions.KEY_PACKAGES:
        assert name in shown
        assert shown[name] == (versions.installed_version(name) or "not installed")


def test_the_internal_error_line_points_to_the_versions(capsys):
    assert cli._failed(RuntimeError("boom"), debug=False) == cli.EXIT_FAILED
    err = capsys.readouterr().err
    assert "internal error (RuntimeError: boom); this is a bug" in err and "hsgon --version" in err
