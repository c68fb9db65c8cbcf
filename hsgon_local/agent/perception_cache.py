"""What the jobs of one benchmark scene share when perception is deterministic (oracle, no noise).

Two levels, both exact (results are byte for byte those of a run without them; only wall time changes):

1. **local graphs by frame** (``frames``): a frame seen again (same pose, depth range and pixels) gives the local
   graph it gave before, and replays the query counters of the original computation;
2. **scans by the frames that led there** (``scans``): the agent's perception state (its global graph, scan
   positions and observed floor) depends only on its free-space map, its depth range and the frames it integrated
   since ``reset``, never on its ranker or its decisions. So at a decision the state another job reached after the
   same frames is restored whole instead of merging them again. While a job's frames so far are a run some job
   integrated already (``chains``), the agent puts them off; at the decision it restores that job's state and
   replays the frames' counters, or, as soon as its frames part ways, integrates the frames it put off. Every job
   of a scene starts with the same 12-view scan, and jobs whose rankers choose alike share the scans after it too.

The frame key holds the pose, the depth range and a checksum of the pixels, and a scan's key starts with the
free-space map, so a cache shared across scenes or cameras never mixes them up. One cache serves one perception
configuration (the benchmark keeps one per scene and configuration); it stays bounded by ``max_scans``.
"""

from __future__ import annotations

import weakref
import zlib
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsgon_local.graph.local_graph import LocalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import Observation

Counters = dict[str, dict[str, float]]  # stage -> counter -> value, as one frame's perception reported them
FrameKey = tuple[Hashable, ...]
Chain = tuple[Hashable, ...]  # the free-space map and depth range, then every frame integrated since reset


def frame_key(observation: Observation, depth_range: float | None) -> FrameKey:
    """A frame's identity for perception: its pose, the depth range it is read with and a checksum of its pixels."""
    pose = observation.pose
    return (pose.x, pose.y, pose.z, pose.yaw, pose.horizon, depth_range, pixel_digest(observation.rgb))


_DIGESTS: dict[int, tuple[weakref.ref[np.ndarray], int]] = {}  # id -> (the array, its checksum), read-only arrays only
_MAX_DIGESTS = 4096


def pixel_digest(rgb: np.ndarray) -> int:
    """The CRC-32 of an image's bytes. A read-only array (the offline world's cached frames, which every job turning
    to that pose shares) is checksummed once while it lives: ~50 us saved per frame seen again."""
    if rgb.flags.writeable:
        return zlib.crc32(np.ascontiguousarray(rgb).data)
    known = _DIGESTS.get(id(rgb))
    if known is not None and known[0]() is rgb:
        return known[1]
    digest = zlib.crc32(np.ascontiguousarray(rgb).data)
    if len(_DIGESTS) >= _MAX_DIGESTS:
        _DIGESTS.clear()
    _DIGESTS[id(rgb)] = (weakref.ref(rgb), digest)
    return digest


def chain_start(grid: ReachableGrid, depth_range: float | None) -> Chain:
    """The first link of a scan key: what the agent was reset with that its perception state depends on."""
    points = np.ascontiguousarray(grid.points)
    return (grid.grid_size, len(points), zlib.crc32(points.data), depth_range)


@dataclass
class CachedFrame:
    local: LocalSceneGraph
    counters: Counters


@dataclass
class ScanState:
    """The agent's perception state after a run of frames (deep copies; point clouds are shared, they are never
    changed in place) and the counters of each of those frames, in order."""

    fields: dict[str, Any]
    counters: tuple[Counters, ...]


@dataclass
class PerceptionCache:
    """Local graphs by frame and perception states by frame run (the module docstring); ``hits`` and
    ``scan_hits`` count what they saved. ``share_scans=False`` keeps the first level only."""

    frames: dict[Hashable, CachedFrame] = field(default_factory=dict)
    hits: int = 0
    share_scans: bool = True
    max_scans: int = 4096
    scans: OrderedDict[Chain, ScanState] = field(default_factory=OrderedDict)
    chains: set[Chain] = field(default_factory=set)  # every frame run some agent integrated with this cache
    scan_hits: int = 0

    def store_scan(self, chain: Chain, state: ScanState) -> None:
        """Keep a decision's state; the oldest goes beyond ``max_scans`` (a job that finds none integrates the
        frames it put off, so forgetting costs time, never a difference)."""
        self.scans[chain] = state
        if len(self.scans) > self.max_scans:
            self.scans.popitem(last=False)

    def saw(self, chain: Chain) -> bool:
        """Whether some agent integrated exactly this frame run; records it when not (forgotten in bulk past
        ``max_scans`` runs per stored scan, with the same safety as above)."""
        if chain in self.chains:
            return True
        if len(self.chains) >= 64 * self.max_scans:
            self.chains.clear()
        self.chains.add(chain)
        return False
