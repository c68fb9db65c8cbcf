"""The episode protocol's settings (docs/protocol.md): what the distance-constrained and unconstrained
settings change. Everything else of the protocol (steps, success distance, scan) is in
``hsgon_local.config.run_config.ProtocolConfig``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Setting:
    name: str
    max_step_metres: float | None  # a movement stops after this much path (None: no limit)
    depth_range: float | None  # farther depth pixels are not perceived (the paper: the same 1.2 m)


SETTINGS = {
    "constrained": Setting("constrained", 1.2, 1.2),
    "unconstrained": Setting("unconstrained", None, 10.0),
}

# The agent's free-space map: the whole reachable grid handed in (the paper's room protocol), or only what its
# depth frames showed it (its own occupancy grid; houses use it). Recorded in a result only when not "given".
MAP_MODES = ("given", "observed")
