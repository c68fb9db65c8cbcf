"""What produced a result: the resolved run configuration with its model and scene files pinned by sha256.

Every episode result and the header of every results file carry it; a job's key carries a digest of
it, so a resumed run with another model, scene file, backend or protocol is refused instead of mixing
two experiments in one file. Credentials never enter it (URLs are recorded without user or password),
nor do local paths: files are named by base name and sha256, so the same run on two machines has the
same digest. The package version is recorded but not part of the digest.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from hsgon_local.config.run_config import RunConfig, iter_model_files
from hsgon_local.models.files import cached_sha256, folder_sha256, resolve_model
from hsgon_local.types.protocol import SETTINGS

Leaf = tuple[str, Any]


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hsgon-local")
    except PackageNotFoundError:
        return "0+unknown"


def scene_files(path: str | None) -> list[Path]:
    if path is None:
        from hsgon_local.world.scenes import builtin_scene_files

        return builtin_scene_files()
    from hsgon_local.world.scenes import scene_file_paths

    return scene_file_paths(path)


def provenance(config: RunConfig) -> dict[str, Any]:
    """The config as data, plus sha256 of every model and scene file it uses (files must exist)."""
    data = config.to_dict()
    data.pop("on_model_failure")  # a policy for failures, not what produced a result: a resume may change it
    scenes = scene_files(config.environment.scenes)
    data["environment"]["scenes"] = "<built-in>" if config.environment.scenes is None else ",".join(f.name for f in scenes)
    for role in ("ranker", "lvlm"):
        if data[role].get("base_url"):
            from hsgon_local.adapters.openai.urls import redact_url  # only the OpenAI-compatible configs have one

            data[role]["base_url"] = redact_url(data[role]["base_url"])
        data[role].pop("cache_dir", None)  # where answers are cached does not change them
    models = {}
    for where, value, role, option in iter_model_files(config):
        path = resolve_model(value, role, option)
        models[where] = {"name": value if "/" not in value else path.name, "file": path.name,
                         "sha256": cached_sha256(path) if path.is_file() else folder_sha256(path)}
    setting = SETTINGS[config.protocol.setting]
    # the movement rule, where it acts and is not the path rule (absent keeps older digests)
    rule = {"constrained_rule": "radius"} if "constrained_rule" in data["protocol"] else {}
    return {
        "config": data,
        "models": models,
        "scenes": {"files": [{"file": f.name, "sha256": cached_sha256(f)} for f in scenes]},
        # what the setting's name stands for, so a reader needs no code to know it
        "derived": {"setting": {"name": setting.name, "max_step_metres": setting.max_step_metres,
                                "depth_range": setting.depth_range, **rule}},
        "version": package_version(),
    }


def digest(record: Mapping[str, Any]) -> str:
    """A short stable digest of a provenance (the version excluded)."""
    payload = {k: v for k, v in record.items() if k != "version"}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, path))
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            out.update(flatten({str(i): v for i, v in enumerate(value)}, path))
        else:
            out[path] = value
    return out


def unflatten(leaves: Iterable[Leaf]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, value in leaves:
        node = out
        *parents, last = path.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return _lists_back(out)


def _lists_back(tree: Any) -> Any:
    """Tables whose keys are 0..n-1 were lists before ``flatten``."""
    if not isinstance(tree, dict):
        return tree
    tree = {k: _lists_back(v) for k, v in tree.items()}
    if tree and all(k.isdigit() for k in tree) and sorted(map(int, tree)) == list(range(len(tree))):
        return [tree[str(i)] for i in range(len(tree))]
    return tree


def split_shared(records: list[Mapping[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """What all provenances share (a results file's header) and what is each one's own (its records)."""
    flat = [flatten(r) for r in records]
    keys = set().union(*flat) if flat else set()
    shared = {k for k in keys if all(k in f for f in flat) and all(f[k] == flat[0][k] for f in flat)}
    header = unflatten(sorted((k, flat[0][k]) for k in shared)) if flat else {}
    own = [unflatten(sorted((k, v) for k, v in f.items() if k not in shared)) for f in flat]
    return header, own


def first_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> tuple[str, Any, Any] | None:
    """The first leaf whose value differs between two provenances, or None: shallow fields first, so a changed
    perception preset is named as ``config.perception``, not as one of the adapter fields it changed."""
    a, b = flatten(old), flatten(new)
    for key in sorted(set(a) | set(b), key=lambda k: (k.count("."), k)):
        if a.get(key, "<absent>") != b.get(key, "<absent>"):
            return key, a.get(key, "<absent>"), b.get(key, "<absent>")
    return None
