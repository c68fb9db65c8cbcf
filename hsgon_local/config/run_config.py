"""The run configuration: the ``RunConfig`` that combines one config per role with the environment and the
episode protocol, the flags built from the configs, and the profiles that name a run's adapters.

An adapter config is data (print it, save it as TOML, compare it, hash it) and knows how to ``build()``
its adapter; heavy packages are imported only inside ``build()``. Each lives beside its adapter and is found
through ``hsgon_local.config.adapter_registry``; profiles, perception presets and ranker tables are data
(``hsgon_local.config.profiles``). What this module refuses: an unknown key, profile, preset or ranker
choice, a value of the wrong type, non-finite numbers, environment and protocol values out of range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, get_type_hints

from hsgon_local.config.adapter_registry import (
    ALL_ROLES,
    FLAGS_SOURCE,
    OPTIONAL_ROLES,
    ROLES,  # noqa: F401 - re-exported: callers import the roles from here
    AdapterConfig,
    ConfigError,
    adapter_class,
    adapter_types,
    bounds,
    check_bounds,
    check_ranges,
    check_value,
    field_name,
    flag,
    load_all_adapter_configs,
    short_model_name,
)
from hsgon_local.config.profiles import PERCEPTION_PRESETS, PROFILE_LVLM, PROFILES, RANKERS
from hsgon_local.types.protocol import CONSTRAINED_RULES, MAP_MODES

FRAME_SIDE = bounds(16, 4096, "pixels")  # larger frames exceed what the renderer and the models take
SEED = bounds(0, 2**32 - 1)  # numpy's seeds are unsigned 32-bit

# oracle and random are the references of every benchmark (oracle: the agent's candidates by true distance, not an
# optimum; random: chance); vlfm is the VLFM-style frontier baseline
RANKER_CHOICES = ("semantic", "nonhier", "random", "nearest", "llm", "likelihood", "cooccurrence", "lgx", "oracle", "vlfm")
FAILURE_POLICIES = ("fail", "fallback")


# ---------------------------------------------------------------- environment and protocol


@dataclass(frozen=True)
class EnvironmentConfig:
    type: str = field(default="offline", metadata=flag(
        "--env", "offline (the built-in box world) or ai2thor (the paper's simulator)", choices=("offline", "ai2thor")))
    scenes: str | None = field(default=None, metadata=flag(
        "--scenes", "scene file (.json/.json.gz), or several separated by commas; default $HSGON_ITHOR_SCENES, else the "
        "built-in scenes", metavar="PATH[,PATH...]"))
    width: int = field(default=224, metadata=flag("--width", "camera image width in pixels (default 224)", **FRAME_SIDE))
    height: int = field(default=224, metadata=flag("--height", "camera image height in pixels (default 224)",
                                                   **FRAME_SIDE))
    fov: float = field(default=90.0, metadata=flag("--fov", "vertical field of view in degrees (default 90)",
                                                   **bounds(1.0, 179.0, "degrees", open_high=True)))
    horizon: float = field(default=30.0, metadata=flag("--horizon", "camera horizon while scanning, degrees down",
                                                       **bounds(-90.0, 90.0, "degrees")))
    # --env ai2thor only: how to reach the simulator (see the README section "Running in AI2-THOR")
    thor_platform: str | None = field(default=None, metadata=flag(
        "--thor-platform", "CloudRendering (headless Vulkan) or Linux64 (X server); default ai2thor's", metavar="NAME"))
    thor_build: str | None = field(default=None, metadata=flag(
        "--thor-build", "a local Unity executable or an ai2thor commit id", metavar="PATH|COMMIT"))
    thor_attach: bool = field(default=False, metadata=flag(
        "--thor-attach", "wait for a Unity editor/player you started to connect (no build is started)"))
    thor_port: int | None = field(default=None, metadata=flag(
        "--thor-port", "port the controller listens on (attach: default 8200)", metavar="P", **bounds(1, 65535)))
    thor_timeout: float = field(default=300.0, metadata=flag(
        "--thor-timeout", "seconds to wait for Unity to start or connect (default 300)", metavar="S",
        **bounds(0.0, 86400.0, "s", open_low=True)))


@dataclass(frozen=True)
class ProtocolConfig:
    """The episode protocol (docs/protocol.md): fixed before any ranker is run."""

    setting: str = field(default="constrained", metadata=flag(
        "--setting", "constrained (1.2 m per step, 1.2 m depth) or unconstrained", choices=("constrained", "unconstrained")))
    max_steps: int = field(default=5, metadata=flag("--max-steps", "movement steps per episode (default 5)",
                                                    **bounds(1, 100)))
    success_distance: float = field(default=1.2, metadata=bounds(0.0, 10.0, "m", open_low=True))
    scan_step_deg: float = field(default=30.0, metadata=bounds(0.0, 360.0, "degrees", open_low=True))  # and divides 360
    arrive_tolerance: float = field(default=0.3, metadata=bounds(0.0, 2.0, "m", open_low=True))
    map: str = field(default="given", metadata=flag(
        "--map", "the agent's free-space map: given (the whole reachable grid, the paper's room protocol) or observed "
        "(its own occupancy grid from depth; houses use it)", choices=MAP_MODES))
    constrained_rule: str = field(default="radius", metadata=flag(
        "--constrained-rule", "where a constrained movement stops: radius (the default, the paper's wording: at the "
        "last path point within 1.2 m straight-line of where the movement began) or path (after 1.2 m of path)",
        choices=CONSTRAINED_RULES))

    def to_dict(self) -> dict[str, Any]:
        """As data; ``map`` only when it is not ``given`` and ``constrained_rule`` only when it is ``radius`` in the
        constrained setting (the only one it acts in), so configurations from before the fields keep their digest,
        whatever the defaults. Read back as a record (``RunConfig.from_dict(..., recorded=True)``: a results
        header), a protocol that doesn't name the rule means ``path``: the rule of every configuration recorded
        before the default became ``radius`` (issue 25)."""
        data = dataclasses.asdict(self)
        if data["map"] == "given":
            del data["map"]
        if data["constrained_rule"] != "radius" or data["setting"] != "constrained":
            del data["constrained_rule"]
        return data


SECTIONS: dict[str, type] = {"environment": EnvironmentConfig, "protocol": ProtocolConfig}


# ---------------------------------------------------------------- the run


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides what an episode does: environment, perception, encoder, ranker, protocol."""

    backend: str
    perception: str
    detector: AdapterConfig
    lvlm: AdapterConfig
    segmenter: AdapterConfig
    text_encoder: AdapterConfig
    ranker: AdapterConfig
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    ranker_choice: str = "semantic"  # the name the user picked (llm, semantic, ...); ``ranker`` is what serves it
    on_model_failure: str = "fail"
    lvlm_cache: bool = True  # ask a model LVLM once per object instance (keyed by graph object)
    seed: int = field(default=0, metadata=SEED)
    # visual embeddings for object association (docs/protocol.md's cosine rule); None: names and geometry only
    image_encoder: AdapterConfig | None = None

    def adapters(self) -> dict[str, AdapterConfig]:
        """The run's adapters by role; an optional role left out (None) is not listed."""
        return {role: getattr(self, role) for role in ALL_ROLES if getattr(self, role) is not None}

    def to_dict(self) -> dict[str, Any]:
        top = {"backend": self.backend, "perception": self.perception, "ranker_choice": self.ranker_choice,
               "on_model_failure": self.on_model_failure, "lvlm_cache": self.lvlm_cache, "seed": self.seed}
        sections = {"environment": dataclasses.asdict(self.environment), "protocol": self.protocol.to_dict()}
        return {**top, **sections, **{role: cfg.to_dict() for role, cfg in self.adapters().items()}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "config", recorded: bool = False) -> RunConfig:
        """A run from data: a user's configuration file (a field left out takes today's default) or, with
        ``recorded``, a configuration a result recorded (``to_dict``'s data, where a missing rule means path)."""
        data = dict(data)
        unknown = sorted(set(data) - {"backend", "perception", "ranker_choice", "on_model_failure", "lvlm_cache", "seed",
                                      *SECTIONS, *ALL_ROLES})
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}")
        base = profile(str(data.get("backend", "local")), where)
        values: dict[str, Any] = {}
        for key, hint in (("backend", "str"), ("perception", "str"), ("ranker_choice", "str"),
                          ("on_model_failure", "str"), ("lvlm_cache", "bool"), ("seed", "int")):
            if key in data:
                values[key] = check_value(data[key], hint, f"{where}: {key}")
        for name, section in SECTIONS.items():
            if name in data:
                values[name] = _section_from_dict(section, data[name], f"{where}: {name}", getattr(base, name))
        if recorded:
            values["protocol"] = _recorded_rule(values.get("protocol", base.protocol), data.get("protocol"))
        for role in ALL_ROLES:
            if role in data:
                values[role] = adapter_from_dict(data[role], role, f"{where}: {role}")
        backend = values.get("backend", base.backend)
        if "ranker_choice" in values and "ranker" not in values:  # the choice names the ranker: fill in its table
            values["ranker"] = ranker_for(backend, values["ranker_choice"], where=f"{where}: ranker_choice")
        elif "ranker" in values and "ranker_choice" not in values:  # and the other way round
            values["ranker_choice"] = _choice_served_by(backend, values["ranker"], where)
        return replace(base, **values).validated(where)

    def validated(self, where: str = "config") -> RunConfig:
        """The whole run checked once, before anything is built; ``where`` is the file it came from (messages name
        its fields) or one of ``FLAGS_SOURCE`` (messages name the flags)."""
        top = "" if where in FLAGS_SOURCE else f"{where}: "
        if self.on_model_failure not in FAILURE_POLICIES:
            raise ConfigError(f"{top or '--on-model-failure: '}on_model_failure must be one of "
                              f"{', '.join(FAILURE_POLICIES)}, got {self.on_model_failure!r}")
        if self.ranker_choice not in RANKER_CHOICES:
            raise ConfigError(f"{top}ranker_choice must be one of {', '.join(RANKER_CHOICES)}, got {self.ranker_choice!r}")
        plugins = [role for role in ("detector", "lvlm", "segmenter")  # a plugin's perception names its own preset
                   if not type(getattr(self, role)).__module__.startswith("hsgon_local.")]
        if self.perception not in PERCEPTION_PRESETS and not (plugins and self.perception.strip()
                                                              and len(self.perception) <= 64):
            raise ConfigError(f"{top or '--perception: '}perception must be one of {', '.join(PERCEPTION_PRESETS)}, "
                              f"got {self.perception[:80]!r}")
        check_ranges(RunConfig, {"seed": self.seed}, lambda f: "--seed" if not top else f"{top}seed")
        validate_environment(self.environment, where)
        validate_protocol(self.protocol, where)
        for role, adapter in self.adapters().items():
            if adapter.role != role:
                raise ConfigError(f"{top}{role}: {adapter.type_name} is a {adapter.role}, not a {role}")
            check_bounds(adapter, where, role)  # every number field within its declared range, before any build
        served = _served_type(self.backend, self.ranker_choice, f"{top}ranker_choice" if top else "--ranker")
        if served != self.ranker.type_name:  # a report labels the run by its choice: they must agree
            raise ConfigError(f"{top}ranker_choice {self.ranker_choice!r} is served by a [ranker] of type {served!r} on "
                              f"the {self.backend} backend, but [ranker] type is {self.ranker.type_name!r}; make them "
                              "agree (or drop one: each fills in the other)")
        return self

    def with_ranker(self, choice: str) -> RunConfig:
        """The same run with another ranker choice, served as this run's backend serves it."""
        return replace(self, ranker=ranker_for(self.backend, choice, self.ranker), ranker_choice=choice)

    def with_setting(self, setting: str) -> RunConfig:
        return replace(self, protocol=replace(self.protocol, setting=setting)).validated()

    def ranker_label(self) -> str:
        """How reports name this run's method: the choice, plus the model where one serves it."""
        model = getattr(self.ranker, "model", None)
        return f"{self.ranker_choice} ({short_model_name(model)})" if model else self.ranker_choice


def _recorded_rule(protocol: ProtocolConfig, data: Any) -> ProtocolConfig:
    """Recorded data that doesn't name ``constrained_rule`` was written under the path rule (``to_dict`` records
    only radius), whatever today's default: so a results header keeps its meaning."""
    named = isinstance(data, Mapping) and "constrained_rule" in data
    return protocol if named else replace(protocol, constrained_rule="path")


def _section_from_dict(section: type, data: Any, where: str, base: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table")
    known = {f.name for f in fields(section)}
    hints = get_type_hints(section)
    values = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"{where}: no field {key!r}; its fields: {', '.join(sorted(known))}")
        values[key] = check_value(value, hints[key], f"{where}.{key}")
    return replace(base, **values)


def adapter_from_dict(data: Any, role: str, where: str) -> AdapterConfig:
    if not isinstance(data, Mapping) or "type" not in data:
        raise ConfigError(f"{where} must be a table with a 'type' (one of {', '.join(adapter_types(role))})")
    return adapter_class(str(data["type"]), role, where).from_dict(data, where)


MIN_FRAME_SIDE, MAX_FRAME_SIDE = FRAME_SIDE["bounds"]


def _section_field(where: str, section: type, name: str) -> str:
    flag_name = next(f.metadata.get("flag") for f in fields(section) if f.name == name)
    return field_name(where, next(k for k, v in SECTIONS.items() if v is section), name, flag_name)


def _check_section(section: Any, where: str, choices: Mapping[str, Sequence[str]]) -> None:
    """Each field of ``choices`` one of its values, then every number field of an environment or protocol within its
    declared range; each named as the user gave it (a file's field or a flag)."""
    for field_, allowed in choices.items():
        value = getattr(section, field_)
        if value not in allowed:
            raise ConfigError(f"{_section_field(where, type(section), field_)} must be one of {', '.join(allowed)}, "
                              f"got {str(value)[:40]!r}")
    check_ranges(type(section), {f.name: getattr(section, f.name) for f in fields(section)},
                 lambda f: _section_field(where, type(section), f.name))


def validate_environment(env: EnvironmentConfig, where: str = "config") -> None:
    def name(field_: str) -> str:
        return _section_field(where, EnvironmentConfig, field_)

    _check_section(env, where, {"type": ENVIRONMENTS})
    if env.scenes is not None and not all(part.strip() for part in env.scenes.split(",")):
        raise ConfigError(f"{name('scenes')} {env.scenes[:80]!r} holds an empty file name (one scene file, or several "
                          "separated by commas)")
    thor = [field_ for field_ in ("thor_platform", "thor_build", "thor_attach", "thor_port")
            if getattr(env, field_) not in (None, False)]
    if env.type != "ai2thor" and (thor or env.thor_timeout != 300.0):
        names = ", ".join(name(field_) for field_ in thor) or name("thor_timeout")
        needs = "--env ai2thor" if where in FLAGS_SOURCE else "environment.type is ai2thor"
        raise ConfigError(f"{names} only applies when {needs} (this run's environment is {env.type})")


def validate_protocol(protocol: ProtocolConfig, where: str = "config") -> None:
    from hsgon_local.types.protocol import SETTINGS

    _check_section(protocol, where, {"setting": SETTINGS, "map": MAP_MODES, "constrained_rule": CONSTRAINED_RULES})
    if 360.0 % protocol.scan_step_deg > 1e-9:
        raise ConfigError(f"{_section_field(where, ProtocolConfig, 'scan_step_deg')} must divide 360, "
                          f"got {protocol.scan_step_deg}")


# ---------------------------------------------------------------- flags built from the configs


@dataclass(frozen=True)
class FieldFlag:
    flag: str
    help: str
    hint: str
    targets: tuple[tuple[str, str], ...]  # (adapter type or section name, field)
    choices: tuple[str, ...] | None = None
    metavar: str | None = None


def field_flags() -> list[FieldFlag]:
    """Every flag that adapter configs and sections declare, merged by flag name (one flag, many targets)."""
    merged: dict[str, FieldFlag] = {}
    owners: list[tuple[str, type]] = [(name, cls) for name, cls in SECTIONS.items()]
    owners += [(name, cls) for name, cls in sorted(load_all_adapter_configs().items())]
    for owner, cls in owners:
        hints = get_type_hints(cls)
        for f in fields(cls):
            meta = f.metadata
            if "flag" not in meta:
                continue
            old = merged.get(meta["flag"])
            targets = (old.targets if old else ()) + ((owner, f.name),)
            merged[meta["flag"]] = FieldFlag(meta["flag"], meta["help"], str(hints[f.name]), targets,
                                             meta.get("choices"), meta.get("metavar"))
    return [merged[k] for k in sorted(merged)]


def apply_field_flag(config: RunConfig, spec: FieldFlag, value: Any) -> tuple[RunConfig, bool]:
    """Set the flag's value on every part of the run that declares it; whether any part did."""
    used = False
    value = check_value(value, spec.hint, spec.flag)
    if isinstance(value, str) and not value.strip():  # a path, a model or a name given empty is a mistake, not a default
        raise ConfigError(f"{spec.flag} must not be empty (leave the flag out for the default)")
    for owner, name in spec.targets:
        if owner in SECTIONS:
            config = replace(config, **{owner: replace(getattr(config, owner), **{name: value})})
            used = True
            continue
        for role, adapter in config.adapters().items():
            if adapter.type_name == owner:
                check_ranges(type(adapter), {name: value}, lambda _: spec.flag)  # named as the user gave it
                config = replace(config, **{role: adapter.with_field(name, value)})
                used = True
    return config, used


# ---------------------------------------------------------------- profiles and presets


ENVIRONMENTS = ("offline", "ai2thor")


def _default(name: str, role: str, where: str) -> AdapterConfig:
    return adapter_class(name, role, where)()


def profile(name: str, where: str = "--backend", perception: str | None = None) -> RunConfig:
    """A named profile's default run: SmolLM2 stays the local LLM; oracle perception, semantic ranker.

    ``perception`` names another preset (as ``with_perception``), so only the configs that preset names load."""
    if name not in PROFILES:
        raise ConfigError(f"{where}: unknown backend {name!r}; choose one of: {', '.join(PROFILES)}")
    data = PROFILES[name]
    preset = perception or data["perception"]
    _check_preset(preset)
    choice = data["ranker_choice"]
    roles = {"text_encoder": _default(data["text_encoder"], "text_encoder", where), **_preset_roles(preset, name)}
    return RunConfig(backend=name, perception=preset, **roles, ranker=_default(RANKERS[name][choice], "ranker", where),
                     ranker_choice=choice)


def profile_names() -> list[str]:
    return list(PROFILES)


def perception_presets() -> list[str]:
    return list(PERCEPTION_PRESETS)


def _preset_roles(preset: str, backend: str) -> dict[str, AdapterConfig]:
    roles = PERCEPTION_PRESETS[preset][backend]
    return {role: _default(name or PROFILE_LVLM[backend], role, "--perception") for role, name in roles.items()}


def _check_preset(preset: str) -> None:
    if preset not in PERCEPTION_PRESETS:
        raise ConfigError(f"--perception: unknown preset {preset!r}; choose one of: {', '.join(PERCEPTION_PRESETS)}")


def with_perception(config: RunConfig, preset: str) -> RunConfig:
    _check_preset(preset)
    return replace(config, perception=preset, **_preset_roles(preset, config.backend))


def _served_type(backend: str, choice: str, where: str = "--ranker") -> str:
    """The ranker type that serves a choice on a backend (``RANKERS``), or an error naming ``where``."""
    table = RANKERS.get(backend)
    if table is None:
        raise ConfigError(f"unknown backend {backend!r}")
    if choice not in table:
        served = [c for c in RANKER_CHOICES if c in table]
        raise ConfigError(f"{where} {choice!r} is not served by the {backend} backend; it serves: {', '.join(served)}")
    return table[choice]


def ranker_for(backend: str, choice: str, current: AdapterConfig | None = None, where: str = "--ranker") -> AdapterConfig:
    """The adapter that serves a ranker choice on a backend (``llm`` is SmolLM2 locally, GPT-4o on openai).

    When the current ranker is of the same adapter type (its model set by a flag), it is kept."""
    served = _served_type(backend, choice, where)
    if current is not None and current.type_name == served:
        return current
    return _default(served, "ranker", where)


def _choice_served_by(backend: str, ranker: AdapterConfig, where: str) -> str:
    """The ranker choice a [ranker] table serves on a backend (a file that gives the table but no ranker_choice)."""
    choices = [choice for choice, served in RANKERS.get(backend, {}).items() if served == ranker.type_name]
    if len(choices) != 1:
        raise ConfigError(f"{where}: ranker type {ranker.type_name!r} serves no single ranker choice on the {backend} "
                          "backend; give ranker_choice too")
    return choices[0]


NO_ADAPTER = "none"  # an optional role's choice that leaves it out


def with_adapter(config: RunConfig, role: str, name: str) -> RunConfig:
    if role in OPTIONAL_ROLES and name == NO_ADAPTER:
        return replace(config, **{role: None})
    cls = adapter_class(name, role, f"--{role.replace('_', '-')}")
    return replace(config, **{role: cls()})


def ground_truth_roles(config: RunConfig) -> list[str]:
    """The perception roles served by an oracle adapter: they read the simulator's ground-truth channel, which a
    camera frame (``hsgon perceive IMAGE``, a robot) does not carry."""
    return [role for role in ("detector", "lvlm", "segmenter") if getattr(config, role).type_name.startswith("oracle")]


def iter_model_files(config: RunConfig) -> Iterable[tuple[str, str, str, str]]:
    """(role.field, registry name or path, role word, the option that sets it) of every model file the run loads."""
    for role, adapter in config.adapters().items():
        flags = {f.name: f.metadata.get("flag") for f in fields(adapter)}
        for name, (value, word) in adapter.model_files().items():
            if value:
                yield f"{role}.{name}", value, word, flags.get(name) or f"{role}.{name}"


def with_options(config: RunConfig, **options: Any) -> RunConfig:
    """Set flag-declared fields by their flag's name (``base_url=...`` for ``--base-url``) on every part of the
    run that takes them; an option no part takes is an error, as on the command line."""
    specs = {spec.flag.lstrip("-").replace("-", "_"): spec for spec in field_flags()} if options else {}
    for name, value in options.items():
        if name not in specs:
            raise ConfigError(f"unknown option {name!r}; options: {', '.join(sorted(specs))}")
        config, used = apply_field_flag(config, specs[name], value)
        if not used:
            raise ConfigError(f"{specs[name].flag} is not used by this run's adapters")
    return config.validated()


def make_run_config(backend: str = "local", ranker: str = "semantic", perception: str = "oracle",
                    **options: Any) -> RunConfig:
    """A run from a profile, a ranker choice, a perception preset and flag options (the CLI's path, in code)."""
    config = profile(backend, perception=perception).with_ranker(ranker)
    return with_options(config, **options)


NOISE_KEYS = {"miss": ("detector", "miss_rate"), "jitter": ("detector", "jitter"), "workspace": ("lvlm", "wrong_rate")}


def with_perception_noise(config: RunConfig, text: str) -> RunConfig:
    """``miss=0.3,workspace=0.2,jitter=4``: the oracle's seeded noise (missed detections, wrong workspace names,
    box jitter in pixels), for perception-robustness studies. Only the oracle adapters take it."""
    for item in (part.strip() for part in text.split(",")):
        key, sep, raw = item.partition("=")
        if not sep or key not in NOISE_KEYS:
            raise ConfigError(f"--perception-noise wants key=value items from {', '.join(NOISE_KEYS)}, got {item!r}")
        role, name = NOISE_KEYS[key]
        adapter = getattr(config, role)
        if not hasattr(adapter, name):
            raise ConfigError(f"--perception-noise {key}= needs the oracle {role} (this run's is {adapter.type_name})")
        try:
            value: Any = int(raw) if name == "jitter" else float(raw)
        except ValueError:
            raise ConfigError(f"--perception-noise {key}= wants a number, got {raw!r}") from None
        if name != "jitter" and not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise ConfigError(f"--perception-noise {key}= is a rate in [0, 1], got {raw!r}")
        if name == "jitter" and not 0 <= value <= 1000:
            raise ConfigError(f"--perception-noise jitter= is 0..1000 pixels, got {raw!r}")
        config = replace(config, **{role: adapter.with_field(name, value)})
    return config
