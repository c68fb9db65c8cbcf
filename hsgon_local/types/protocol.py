"""The episode protocol's settings (docs/protocol.md): what the distance-constrained and unconstrained
settings change. Everything else of the protocol (steps, success distance, scan) is in
``hsgon_local.config.run_config.ProtocolConfig``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

# How a constrained movement is cut (docs/protocol.md, "Settings"): "path" stops it after max_step_metres of path;
# "radius" (the paper's wording) at the last path point before the path first leaves the max_step_metres circle
# around where the movement began. Recorded in a result only when "radius" in the constrained setting.
CONSTRAINED_RULES = ("path", "radius")


@dataclass(frozen=True)
class Setting:
    name: str
    max_step_metres: float | None  # a movement is cut at this many metres (None: no limit), by ``constrained_rule``
    depth_range: float | None  # farther depth pixels are not perceived (the paper: the same 1.2 m)
    constrained_rule: str = "radius"  # one of CONSTRAINED_RULES; acts only where max_step_metres is set


SETTINGS = {
    "constrained": Setting("constrained", 1.2, 1.2),
    "unconstrained": Setting("unconstrained", None, 10.0),
}



def setting_for(name: str, constrained_rule: str = "radius") -> Setting:
    """The named setting (``SETTINGS``) with the movement rule a protocol chose."""
    if constrained_rule not in CONSTRAINED_RULES:
        raise ValueError(f"constrained_rule must be one of {', '.join(CONSTRAINED_RULES)}, got {constrained_rule!r}")
    return replace(SETTINGS[name], constrained_rule=constrained_rule)


# The agent's free-space map: the whole reachable grid handed in (the paper's room protocol), or only what its
# depth frames showed it (its own occupancy grid; houses use it). Recorded in a result only when not "given".
MAP_MODES = ("given", "observed")
