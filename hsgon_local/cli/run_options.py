"""The run-configuration flags of ``hsgon episode``, ``hsgon benchmark run`` and ``hsgon config show``.

They are built from the registered configs (``hsgon_local.config.run_config.field_flags``), so every adapter field a
user may set has exactly one flag, with one meaning, in every command. Every flag defaults to "not
given": the value comes from ``--config FILE`` or the ``--backend`` profile, and a given flag overrides
it. A flag that no adapter of the run uses is refused (it would silently do nothing).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from hsgon_local.config.run_config import (
    ALL_ROLES,
    FAILURE_POLICIES,
    NO_ADAPTER,
    RANKER_CHOICES,
    ROLES,
    FieldFlag,
    RunConfig,
    adapter_types,
    apply_field_flag,
    field_flags,
    perception_presets,
    profile,
    profile_names,
    with_adapter,
    with_perception,
    with_perception_noise,
)
from hsgon_local.types.errors import UserError

BENCHMARK_ONLY_LISTS = {"--setting"}  # a benchmark crosses settings with --settings instead


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _type_of(spec: FieldFlag) -> Any:
    if "float" in spec.hint:
        return float
    if "int" in spec.hint and "bool" not in spec.hint:
        return int
    return str


def add_run_options(parser: argparse.ArgumentParser, benchmark: bool = False) -> None:
    group = parser.add_argument_group("run configuration (defaults: --config FILE, else the --backend profile)")
    group.add_argument("--config", metavar="FILE.toml", help="a run configuration file (`hsgon config show --toml`)")
    group.add_argument("--backend", choices=profile_names(), help="model profile (default local)")
    group.add_argument("--perception", choices=perception_presets(),
                       help="oracle: simulator masks; oracle-boxes: simulator boxes + the backend's LVLM")
    if not benchmark:
        group.add_argument("--ranker", choices=RANKER_CHOICES, help="how to choose the next workspace (default semantic)")
    for role in ROLES:
        if role != "ranker":
            group.add_argument(f"--{role.replace('_', '-')}", choices=adapter_types(role), help=f"the {role} adapter")
    group.add_argument("--image-encoder", choices=[*adapter_types("image_encoder"), NO_ADAPTER],
                       help="visual embeddings of each detection for object association (default none: names and "
                            "geometry only)")
    group.add_argument("--on-model-failure", choices=FAILURE_POLICIES,
                       help="fail (default): stop when a model ranker served none of an episode's decisions; "
                            "fallback: use the semantic score and label it")
    group.add_argument("--seed", type=int, help="seed of the episode and the seeded adapters (default 0)")
    group.add_argument("--perception-noise", metavar="miss=R,workspace=R,jitter=PX",
                       help="seeded oracle noise: missed detections, wrong workspace names, box jitter")
    for spec in field_flags():
        if benchmark and spec.flag in BENCHMARK_ONLY_LISTS:
            continue
        if "bool" in spec.hint:  # a switch: given means true
            group.add_argument(spec.flag, dest=_dest(spec.flag), action="store_const", const=True, default=None,
                               help=spec.help)
            continue
        extra: dict[str, Any] = {"choices": spec.choices} if spec.choices else {}
        if spec.metavar:
            extra["metavar"] = spec.metavar
        group.add_argument(spec.flag, dest=_dest(spec.flag), type=_type_of(spec), help=spec.help, **extra)


def base_config(args: argparse.Namespace) -> RunConfig:
    """The run before the ranker choice: --config or --backend, then perception and role overrides."""
    if args.config and args.backend:
        raise UserError("--config and --backend both given: the file names its backend; drop one of them")
    if args.config:
        from hsgon_local.config.toml_io import load_config_file

        config = load_config_file(args.config)
    else:
        config = profile(args.backend or "local")
    if args.perception:
        config = with_perception(config, args.perception)
    if args.perception_noise is not None:  # given empty is refused, not ignored
        config = with_perception_noise(config, args.perception_noise)
    for role in ALL_ROLES:
        name = getattr(args, role, None) if role != "ranker" else None
        if name:
            config = with_adapter(config, role, name)
    from dataclasses import replace

    if args.on_model_failure:
        config = replace(config, on_model_failure=args.on_model_failure)
    if args.seed is not None:
        config = replace(config, seed=args.seed)
    return config


def given_field_flags(args: argparse.Namespace) -> list[tuple[FieldFlag, Any]]:
    return [(spec, getattr(args, _dest(spec.flag))) for spec in field_flags()
            if getattr(args, _dest(spec.flag), None) is not None]


def configure(base: RunConfig, ranker: str | None, setting: str | None, flags: Sequence[tuple[FieldFlag, Any]],
              used: set[str]) -> RunConfig:
    """One job's config: the ranker choice and setting, then the flags (``used`` collects those that applied)."""
    config = base.with_ranker(ranker) if ranker else base
    if setting:
        config = config.with_setting(setting)
    for spec, value in flags:
        config, applied = apply_field_flag(config, spec, value)
        if applied:
            used.add(spec.flag)
    return config.validated("command line")


def refuse_unused(flags: Sequence[tuple[FieldFlag, Any]], used: set[str], config: RunConfig) -> None:
    unused = [spec.flag for spec, _ in flags if spec.flag not in used]
    if unused:
        parts = ", ".join(f"{role} {adapter.type_name}" for role, adapter in config.adapters().items())
        raise UserError(f"{', '.join(unused)} {'is' if len(unused) == 1 else 'are'} not used by this run's adapters "
                        f"({parts}); drop it, or pick an adapter that takes it")


def episode_config(args: argparse.Namespace) -> RunConfig:
    base = base_config(args)
    flags = given_field_flags(args)
    used: set[str] = set()
    config = configure(base, args.ranker, None, flags, used)
    refuse_unused(flags, used, config)
    return config
