"""Run configurations as TOML: a small writer of our own (tables of scalars and lists) and the standard
reader (``tomllib``).

TOML has no null: a field whose value is None is left out, and reading fills in its default.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hsgon_local.config.run_config import ConfigError, RunConfig


def _scalar(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"{where}: {value} can't be written to TOML (not finite)")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v, where) for v in value) + "]"
    raise ConfigError(f"{where}: can't write {type(value).__name__} to TOML")


def dumps(data: Mapping[str, Any]) -> str:
    """Top-level scalars first, then one ``[table]`` per nested mapping (recursively, dotted names)."""
    lines: list[str] = []
    _write_table(data, "", lines)
    return "\n".join(lines).strip() + "\n"


def _write_table(data: Mapping[str, Any], name: str, lines: list[str]) -> None:
    arrays = {k: v for k, v in data.items()
              if isinstance(v, (list, tuple)) and v and all(isinstance(item, Mapping) for item in v)}
    scalars = {k: v for k, v in data.items() if not isinstance(v, Mapping) and v is not None and k not in arrays}
    tables = {k: v for k, v in data.items() if isinstance(v, Mapping)}
    if name and (scalars or not (tables or arrays)):
        lines += ["", f"[{name}]"]
    for key, value in scalars.items():
        lines.append(f"{key} = {_scalar(value, f'{name}.{key}' if name else key)}")
    for key, value in tables.items():
        _write_table(value, f"{name}.{key}" if name else key, lines)
    for key, items in arrays.items():  # arrays of tables: [[name.key]]
        full = f"{name}.{key}" if name else key
        for item in items:
            lines += ["", f"[[{full}]]"]
            lines += [f"{k} = {_scalar(v, f'{full}.{k}')}" for k, v in item.items() if v is not None]


def loads(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None


def config_to_toml(config: RunConfig) -> str:
    """The run as a configuration file. Unlike the recorded data (``to_dict``), the file names the constrained
    rule always: a file a user reads back takes today's default for what it leaves out."""
    data = config.to_dict()
    data["protocol"] = {**data["protocol"], "constrained_rule": config.protocol.constrained_rule}
    return dumps(data)


CONFIG_LIMIT_BYTES = 1_000_000


def load_config_file(path: str | Path) -> RunConfig:
    """A ``RunConfig`` from a TOML file; every error names the file and the field."""
    from hsgon_local.types.files import UserFileError, read_user_text

    path = Path(path).expanduser()
    if path.is_dir():
        raise ConfigError(f"--config: {path} is a directory; give a .toml file (`hsgon config show --toml > run.toml`)")
    try:  # a run configuration is a few hundred bytes: /dev/zero or a huge file is refused before it is read
        text = read_user_text(path, CONFIG_LIMIT_BYTES, "--config")
    except UserFileError as exc:
        raise ConfigError(str(exc)) from None
    return RunConfig.from_dict(loads(text, str(path)), where=str(path))
