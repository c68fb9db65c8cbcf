"""Declared ranges (issue #23): every number field of every config a user can set declares its range beside the
field, and every edge checks it before any work, naming what the user wrote: a config file's field
(``run.toml: ranker.room_weight``), a flag (``--room-weight``), a library call (``SemanticConfig.room_weight`` or the
option's flag name). Finite numbers only; numpy scalars are numbers."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hsgon_local.cli import EXIT_BAD_INPUT, main
from hsgon_local.config.adapter_registry import (
    BUILTIN_CONFIG_MODULES,
    ConfigError,
    load_all_adapter_configs,
    range_problem,
)
from hsgon_local.config.run_config import SECTIONS, RunConfig, field_flags, make_run_config, profile
from hsgon_local.config.toml_io import load_config_file


def _is_number(f: Any) -> bool:
    text = str(f.type)
    return ("int" in text or "float" in text) and "bool" not in text


def _owners() -> list[tuple[str, str | None, type]]:
    """(TOML section, adapter type or None, class) of every config a user can set."""
    owners: list[tuple[str, str | None, type]] = [(name, None, cls) for name, cls in SECTIONS.items()]
    builtin = {name for names in BUILTIN_CONFIG_MODULES.values() for name in names}  # not a plugin a test registered
    owners += [(cls.role, name, cls) for name, cls in sorted(load_all_adapter_configs().items()) if name in builtin]
    return owners


RANGED = [(section, type_name, f) for section, type_name, cls in _owners() for f in fields(cls) if "bounds" in f.metadata]


def test_every_number_field_declares_its_range_and_its_default_is_inside() -> None:
    undeclared = [f"{cls.__name__}.{f.name}" for _, _, cls in _owners() for f in fields(cls)
                  if _is_number(f) and "bounds" not in f.metadata]
    assert not undeclared, f"number fields without a declared range: {undeclared}"
    assert "bounds" in next(f for f in fields(RunConfig) if f.name == "seed").metadata
    for _, _, cls in _owners():
        instance = cls()
        for f in fields(cls):
            if "bounds" in f.metadata:
                assert range_problem(f, getattr(instance, f.name)) is None, (cls.__name__, f.name)


HOSTILE = [("nan", "must be"), ("inf", "must be"), ("-inf", "must be"), ("-1e300", "must be"), ("1e300", "must be"),
           ('"3"', "must be"), ("[1]", "must be")]


def _table(section: str, type_name: str | None, line: str) -> str:
    head = f"[{section}]\n" + (f'type = "{type_name}"\n' if type_name else "")
    if section == "environment" and line.startswith("thor"):
        head += 'type = "ai2thor"\n'
    return head + line + "\n"


@pytest.mark.parametrize("section,type_name,f", RANGED, ids=[f"{s}.{t or ''}.{f.name}" for s, t, f in RANGED])
def test_a_config_file_names_the_field_for_every_hostile_value(section: str, type_name: str | None, f: Any,
                                                               tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    low, high = f.metadata["bounds"]
    below = f"{low - 1}" if "float" not in str(f.type) else f"{low - 1.5}"
    above = f"{high + 1}" if "float" not in str(f.type) else f"{high * 2 + 1.5}"
    cases = [*HOSTILE, (below, "must be"), (above, "must be"), ("1" + "0" * 400, "must be")]
    for value, words in cases:
        path.write_text(_table(section, type_name, f"{f.name} = {value}"))
        with pytest.raises(ConfigError) as info:
            load_config_file(path)
        message = str(info.value)
        assert f"run.toml: {section}.{f.name}" in message and words in message, (value, message)
        assert len(message) < 400, message  # a 400-digit number is not echoed whole


def test_a_config_file_in_range_reads_back_as_written(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('[ranker]\ntype = "semantic"\nroom_weight = 0.5\n[protocol]\nmax_steps = 7\n'
                    '[detector]\ntype = "oracle-detector"\nmiss_rate = 1\n')
    config = load_config_file(path)
    assert (config.ranker.room_weight, config.protocol.max_steps, config.detector.miss_rate) == (0.5, 7, 1.0)


# One run per flag that the flag's adapter serves: the flag's range is checked before anything is built.
FLAG_RUNS = {"--detector-threshold": ["--perception", "models", "--detector", "centernet-onnx"],
             "--perception-threads": ["--perception", "models", "--detector", "centernet-onnx"],
             "--torch-threads": ["--perception", "models", "--segmenter", "langsam"],
             "--llm-threads": ["--ranker", "llm"],
             "--vlm-image-tokens": ["--perception", "models", "--lvlm", "llamacpp-vlm"],
             "--thor-port": ["--env", "ai2thor"], "--thor-timeout": ["--env", "ai2thor"]}
RANGED_FLAGS = sorted({spec.flag for spec in field_flags()} & {f.metadata.get("flag") for _, _, f in RANGED})


@pytest.mark.parametrize("flag", RANGED_FLAGS)
def test_every_ranged_flag_names_itself(flag: str, capsys) -> None:
    spec = next(f for _, _, f in RANGED if f.metadata.get("flag") == flag)
    low, high = spec.metadata["bounds"]
    whole = "float" not in str(spec.type)
    for value in (["nan", "inf", "-1e300", "1e300"] if not whole else []) + [str(int(low) - 1), str(int(high) + 1)]:
        code = main(["config", "show", *FLAG_RUNS.get(flag, []), flag, value])
        err = capsys.readouterr().err
        assert code == EXIT_BAD_INPUT, (flag, value, err)
        assert "Traceback" not in err and err.count("\n") == 1, err
        assert flag in err and "must be" in err, (flag, value, err)
    if whole:  # a number with a point for a whole-number flag: argparse's own refusal, naming the flag
        with pytest.raises(SystemExit) as info:
            main(["config", "show", *FLAG_RUNS.get(flag, []), flag, "1.5"])
        assert info.value.code == EXIT_BAD_INPUT and flag in capsys.readouterr().err


def test_the_seed_is_in_range_at_every_edge(tmp_path: Path, capsys) -> None:
    code = main(["config", "show", "--seed", "-1"])
    assert code == EXIT_BAD_INPUT and "--seed must be 0..4294967295" in capsys.readouterr().err
    path = tmp_path / "run.toml"
    path.write_text("seed = 4294967296\n")
    with pytest.raises(ConfigError, match="run.toml: seed must be 0..4294967295"):
        load_config_file(path)


def test_library_options_accept_numpy_scalars_and_refuse_the_rest() -> None:
    config = make_run_config(room_weight=np.float32(0.5), max_steps=np.int64(7), width=np.int32(320))
    assert config.ranker.room_weight == 0.5 and type(config.ranker.room_weight) is float
    assert config.protocol.max_steps == 7 and type(config.protocol.max_steps) is int
    assert config.environment.width == 320 and type(config.environment.width) is int
    for options, words in [({"room_weight": math.nan}, "--room-weight must be a finite number"),
                           ({"room_weight": -1.0}, "--room-weight must be in [0, 1000], got -1.0"),
                           ({"room_weight": "1"}, "--room-weight must be a number"),
                           ({"max_steps": np.float64(3.0)}, "--max-steps must be a whole number"),
                           ({"max_steps": True}, "--max-steps must be a whole number"),
                           ({"max_steps": 10**400}, "--max-steps must be 1..100"),
                           ({"width": np.int64(8)}, "--width must be 16..4096 pixels")]:
        with pytest.raises(ConfigError) as info:
            make_run_config(**options)
        assert words in str(info.value), (options, str(info.value))


def test_a_config_made_in_code_is_checked_where_it_is_made() -> None:
    classes = load_all_adapter_configs()
    with pytest.raises(ConfigError, match=r"SemanticConfig.room_weight must be in \[0, 1000\], got -1"):
        classes["semantic"](room_weight=-1)
    with pytest.raises(ConfigError, match="OracleDetectorConfig.miss_rate must be in"):
        classes["oracle-detector"](miss_rate=float("nan"))
    with pytest.raises(ConfigError, match="OracleDetectorConfig.jitter must be a whole number"):
        classes["oracle-detector"](jitter=2.5)
    made = classes["oracle-detector"](miss_rate=np.float64(0.25), jitter=np.int16(3))
    assert (type(made.miss_rate), type(made.jitter)) == (float, int)
    assert made.to_dict() == classes["oracle-detector"](miss_rate=0.25, jitter=3).to_dict()
    base = profile("local")
    with pytest.raises(ConfigError, match="protocol.max_steps|--max-steps"):
        RunConfig(**{**{f.name: getattr(base, f.name) for f in fields(base)},
                     "protocol": type(base.protocol)(max_steps=0)}).validated()
