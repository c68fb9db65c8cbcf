"""Point clouds and the voxel math the graph measures with: a node's bounded points with their full-resolution
occupancy on a 5 cm voxel grid (``PointCloud``), overlap, contact and footprint tests on packed voxel codes.

The association rules that use them are in ``graph.association``; the reasons for full-resolution occupancy
(a subsample leaves holes in a big face) in that module's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

MAX_POINTS = 1500  # points kept per node: enough for overlap tests, bounded memory
VOXEL = 0.05  # metres: the grid on which point overlap is measured
_FIELD = (1 << 21) - 1  # one axis of a voxel code
_Y_BITS = np.int64(_FIELD << 21)


def bound_points(points: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """At most ``limit`` points, evenly spaced through the array (deterministic)."""
    if len(points) <= limit:
        return points
    return points[_spread(len(points), limit)]


@lru_cache(maxsize=1024)  # ~12 MB at most: clouds of the same size recur (two views of a node, one frame per setting)
def _spread(count: int, limit: int) -> np.ndarray:
    index = np.linspace(0, count - 1, limit).round().astype(int)
    index.flags.writeable = False
    return index


def sorted_unique(codes: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array, by sorting: numpy 2's hash-based ``unique`` is 20-40x slower on
    voxel codes."""
    ordered = np.sort(codes)
    if len(ordered) < 2:
        return ordered
    first = np.empty(len(ordered), dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    return ordered[first]


def members(codes: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Which of ``codes`` (any shape) are in ``keys``, a non-empty sorted unique array (a binary search each)."""
    found = np.searchsorted(keys, codes)
    np.minimum(found, len(keys) - 1, out=found)
    return keys[found] == codes


def voxel_keys(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """Sorted unique int64 codes of the voxels the points occupy (21 bits per axis: +-52 km at 5 cm)."""
    cells = np.floor(np.asarray(points) / voxel).astype(np.int64) + (1 << 20)
    return sorted_unique((cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2])


def voxel_overlap(keys_a: np.ndarray, keys_b: np.ndarray) -> float:
    """Share of the smaller voxel set that the other also occupies (0..1)."""
    if len(keys_a) == 0 or len(keys_b) == 0:
        return 0.0
    small, large = (keys_a, keys_b) if len(keys_a) <= len(keys_b) else (keys_b, keys_a)
    return int(np.count_nonzero(members(small, large))) / len(small)


def point_overlap(a: np.ndarray, b: np.ndarray, voxel: float = VOXEL) -> float:
    """Share of the smaller cloud's voxels that the other cloud also occupies (0..1)."""
    return voxel_overlap(voxel_keys(a, voxel), voxel_keys(b, voxel))


# The 26 neighbours of a voxel and itself, as offsets on the packed codes: each axis field
# stays inside its 21 bits for any cell within +-52 km, so adding a packed offset never borrows.
_NEIGHBOUR_OFFSETS = np.array(
    [(dx << 42) + (dy << 21) + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], dtype=np.int64
)


def voxel_contact(keys_a: np.ndarray, keys_b: np.ndarray) -> int:
    """How many voxels of the smaller set occupy or neighbour (26-connectivity) a voxel of the other."""
    small, large = (keys_a, keys_b) if len(keys_a) <= len(keys_b) else (keys_b, keys_a)
    if len(small) == 0:
        return 0
    near = members(small[:, None] + _NEIGHBOUR_OFFSETS[None, :], large)
    return int(near.any(axis=1).sum())


def footprint_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique x-z cells (the horizontal footprint) of a voxel set."""
    return sorted_unique(keys & ~_Y_BITS)


def interval_overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Length shared by two intervals over the shorter one's length (0..1; 1 when either is a point inside)."""
    shared = min(a[1], b[1]) - max(a[0], b[0])
    shorter = min(a[1] - a[0], b[1] - b[0])
    if shared < 0:
        return 0.0
    return 1.0 if shorter <= 0 else min(1.0, shared / shorter)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.dot(a, b) / max(1e-12, float(np.linalg.norm(a) * np.linalg.norm(b))))


def extents_touch(a: tuple[list[float], list[float]], b: tuple[list[float], list[float]]) -> bool:
    """Whether two padded boxes intersect: a cheap test before the voxel overlap (plain floats:
    numpy's per-call overhead dominates on three numbers)."""
    return all(a[0][k] <= b[1][k] and b[0][k] <= a[1][k] for k in range(3))


def voxel_cells(keys: np.ndarray) -> np.ndarray:
    """(N, 3) integer cells of packed voxel codes (the inverse of ``voxel_keys``)."""
    return np.stack([(keys >> 42) & _FIELD, (keys >> 21) & _FIELD, keys & _FIELD], axis=1) - (1 << 20)


def footprints_touch(a: tuple[list[float], list[float]], b: tuple[list[float], list[float]]) -> bool:
    return a[0][0] <= b[1][0] and b[0][0] <= a[1][0] and a[0][2] <= b[1][2] and b[0][2] <= a[1][2]


@dataclass(frozen=True)
class PointCloud:
    """A node's world points (bounded) with what matching needs, computed once.

    ``voxels`` is the occupancy of every point ever given (computed before the bound, and a
    union over absorbed views), so the bound on ``points`` never shrinks what overlap tests see;
    ``extent`` (padded by one voxel) likewise covers every point; ``position`` is the mean of
    ``points``.
    """

    points: np.ndarray
    voxels: np.ndarray
    extent: tuple[list[float], list[float]]
    position: tuple[float, float, float]

    @classmethod
    def of(cls, points: np.ndarray) -> PointCloud:
        full = np.asarray(points, dtype=float)
        if full.ndim != 2 or full.shape[1] != 3 or len(full) == 0:
            raise ValueError(f"a node's points must be a non-empty (N, 3) array, got shape {full.shape}")
        columns = [full[:, k] for k in range(3)]  # three column reductions: ~10x faster than one along axis 0
        lows, highs = [float(c.min()) for c in columns], [float(c.max()) for c in columns]
        if not all(map(math.isfinite, lows + highs)):  # a NaN makes its column's min and max NaN, an inf one of them
            raise ValueError("a node's points hold NaN or infinite coordinates: drop invalid depth before building nodes")
        extent = ([v - VOXEL for v in lows], [v + VOXEL for v in highs])
        voxels = voxel_keys(full)  # before the bound: a subsample leaves holes in a big face's occupancy
        points = bound_points(full)
        return cls(points, voxels, extent, tuple(float(v) for v in points.mean(axis=0)))  # type: ignore[arg-type]

    @property
    def vertical(self) -> tuple[float, float]:
        """The cloud's height interval (y), without the extent's padding."""
        return (self.extent[0][1] + VOXEL, self.extent[1][1] - VOXEL)

    def absorb(self, other: PointCloud) -> PointCloud:
        points = bound_points(np.concatenate([self.points, other.points]))
        extent = ([min(a, b) for a, b in zip(self.extent[0], other.extent[0], strict=True)],
                  [max(a, b) for a, b in zip(self.extent[1], other.extent[1], strict=True)])
        position = tuple(float(v) for v in points.mean(axis=0))
        voxels = sorted_unique(np.concatenate([self.voxels, other.voxels]))  # np.union1d, faster
        return PointCloud(points, voxels, extent, position)  # type: ignore[arg-type]


class CloudGeometry:
    """``points``, ``position``, ``voxels`` and ``extent`` of a node, from its PointCloud.

    Assigning ``points`` directly (tests, tools) rebuilds the cloud, so derived values never go stale.
    """

    cloud: PointCloud

    @property
    def points(self) -> np.ndarray:
        return self.cloud.points

    @points.setter
    def points(self, value: np.ndarray) -> None:
        self.cloud = PointCloud.of(value)

    @property
    def position(self) -> tuple[float, float, float]:
        return self.cloud.position

    @property
    def voxels(self) -> np.ndarray:
        return self.cloud.voxels

    @property
    def extent(self) -> tuple[list[float], list[float]]:
        return self.cloud.extent


