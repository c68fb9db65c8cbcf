"""Room segmentation of an observed free-space grid: which grid points form one room, and where the doorways are.

The input is any set of free grid points (x, z) on one lattice: the full reachable grid, or the part
of it a robot has observed. A doorway is a narrow passage: free space one grid point wide, for some
depth, between two places that are each big enough to be a room. The rules:

1. Distance transform: for every free cell, the Euclidean distance (in cells) from its centre to the
   nearest non-free cell centre (cells beyond the set's bounding box count as non-free).
   A cell on the edge of free space has 1.
2. Pinch cells: free cells whose two neighbours along x, or whose two neighbours along z, are both
   not free: there the free space is one grid point (0.25 m) wide. A door of a house is about 0.9 m
   wide; the robot's centre keeps ~0.2 m from each jamb, so its free space through a door is one or two
   points wide, and iTHOR's rooms themselves are rarely one point wide (between furniture they are
   two or more: measured on the 60 rooms, tests/test_rooms.py).
3. Doorway candidates: 4-connected runs of pinch cells at least ``MIN_DOOR_DEPTH`` (2 cells, 0.5 m)
   long: a wall and the robot's clearance on both sides of it. A single pinch cell is a gap between
   furniture, not a door.
4. Rooms: the 4-connected components of the free cells once the candidates are taken out.
5. Merging: while some component covers less than ``MIN_ROOM_AREA`` (1.5 m^2, below the smallest
   iTHOR room's 2.3 m^2 of free floor) or has no cell ``MIN_PEAK`` (2 cells, 0.5 m) from the edge of
   free space (a strip, not a room), it joins the neighbouring component through the shortest
   candidate it touches (the least door-like passage; ties: the larger neighbour, then the lower id);
   the smallest weak component goes first. A candidate that touches one
   component only (a dead end, or a loop back into the same room) is part of that room.
6. Candidate cells go to the room they touch; one touching two rooms is a doorway, its cells split
   between the two rooms by breadth-first distance (ties to the lower room). Rooms are numbered in the
   (x, z) order of their first point.

It refuses to name rooms, to use object labels or scene room labels, and to guess beyond the grid it
is given: a doorway the robot has not seen through joins nothing.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hsgon_local.mapping.grid import ReachableGrid

MIN_DOOR_DEPTH = 2  # cells; a run of one-point-wide free space at least this long is a doorway candidate
MIN_ROOM_AREA = 1.5  # square metres; smaller components are parts of a neighbouring room
MIN_PEAK = 2.0  # cells; a component with no cell this far from the edge of free space is not a room
_CHUNK = 2048  # free cells per block in the distance transform
_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass(frozen=True)
class Doorway:
    """A narrow passage between two segmented rooms: its middle cell and how many cells deep it is."""

    rooms: tuple[int, int]
    point: tuple[float, float]  # x, z of the passage's middle cell
    depth: int  # cells along the passage


@dataclass(frozen=True)
class RoomSegmentation:
    labels: np.ndarray  # (N,) room index of each input point, in input order
    areas: tuple[float, ...]  # square metres per room
    doorways: tuple[Doorway, ...]

    @property
    def count(self) -> int:
        return len(self.areas)


def segment_rooms(points: np.ndarray, grid_size: float) -> RoomSegmentation:
    """Segment free grid points (N, 2: x, z, on a ``grid_size`` lattice) into rooms (rules 1-6)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(points) == 0:
        return RoomSegmentation(np.zeros(0, dtype=np.int64), (), ())
    cells = np.round(points / grid_size).astype(np.int64)
    origin = cells.min(axis=0) - 1
    local = cells - origin
    free = np.zeros(tuple(int(v) for v in local.max(axis=0) + 2), dtype=bool)
    free[local[:, 0], local[:, 1]] = True
    distance = distance_transform(free)
    candidates = _components(door_candidates(free))
    candidates = [run for run in candidates if len(run) >= MIN_DOOR_DEPTH]
    in_door = np.zeros(free.shape, dtype=bool)
    for run in candidates:
        for i, j in run:
            in_door[i, j] = True
    parts = _components(free & ~in_door)
    label = np.full(free.shape, -1, dtype=np.int64)
    for k, part in enumerate(parts):
        for i, j in part:
            label[i, j] = k
    touching = [sorted({int(label[i + di, j + dj]) for i, j in run for di, dj in _STEPS} - {-1}) for run in candidates]
    parent = _merge(parts, distance, touching, [len(run) for run in candidates], grid_size)
    root = {k: _find(parent, k) for k in range(len(parts))}
    label = np.where(label >= 0, np.vectorize(lambda k: root.get(int(k), -1), otypes=[np.int64])(label), -1)
    doorways = _assign_doors(label, candidates)
    next_label = int(label.max()) + 1
    for island in _components(free & (label < 0)):  # candidates touching no room: a grid that is all passage
        for i, j in island:
            label[i, j] = next_label
        next_label += 1
    numbering: dict[int, int] = {}
    for i, j in np.argwhere(free):  # row-major: (x, z) order
        numbering.setdefault(int(label[i, j]), len(numbering))
    labels = np.array([numbering[int(label[i, j])] for i, j in local], dtype=np.int64)
    areas = np.bincount(labels, minlength=len(numbering)) * grid_size * grid_size
    doors = sorted({
        Doorway(tuple(sorted((numbering[a], numbering[b]))), tuple(float(v) for v in (np.array(cell) + origin) * grid_size),
                depth)  # type: ignore[arg-type]
        for a, b, cell, depth in doorways
    }, key=lambda d: (d.rooms, d.point))
    return RoomSegmentation(labels, tuple(float(a) for a in areas), tuple(doors))


def segment_grid(grid: ReachableGrid, observed: np.ndarray | None = None) -> RoomSegmentation:
    """Segment the observed part of a reachable grid: ``observed`` is a boolean mask over ``grid.points``
    (None: all of it); the labels follow the observed points in ``grid.points`` order."""
    if observed is None:
        return segment_rooms(grid.points, grid.grid_size)
    mask = np.asarray(observed, dtype=bool)
    if mask.shape != (len(grid.points),):
        raise ValueError(f"observed must be a boolean mask over the grid's {len(grid.points)} points, not {mask.shape}")
    return segment_rooms(grid.points[mask], grid.grid_size)


def distance_transform(free: np.ndarray) -> np.ndarray:
    """Rule 1: per free cell, the Euclidean distance in cells to the nearest non-free cell (0 where not free)."""
    padded = np.pad(free, 1, constant_values=False)
    around = np.zeros_like(padded)  # only non-free cells next to a free one can be nearest
    around[1:, :] |= padded[:-1, :]
    around[:-1, :] |= padded[1:, :]
    around[:, 1:] |= padded[:, :-1]
    around[:, :-1] |= padded[:, 1:]
    edge = np.argwhere(~padded & around).astype(float) - 1.0
    inside = np.argwhere(free)
    out = np.zeros(free.shape, dtype=float)
    for start in range(0, len(inside), _CHUNK):
        block = inside[start:start + _CHUNK]
        gaps = block[:, None, :].astype(float) - edge[None, :, :]
        out[block[:, 0], block[:, 1]] = np.sqrt((gaps * gaps).sum(axis=2)).min(axis=1)
    return out


def door_candidates(free: np.ndarray) -> np.ndarray:
    """Rule 2: free cells whose two x neighbours, or two z neighbours, are both not free."""
    padded = np.pad(free, 1, constant_values=False)
    across_x = ~padded[:-2, 1:-1] & ~padded[2:, 1:-1]
    across_z = ~padded[1:-1, :-2] & ~padded[1:-1, 2:]
    return free & (across_x | across_z)


def _components(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """4-connected components of a mask, each in (x, z) order, components in the order of their first cell."""
    seen = np.zeros(mask.shape, dtype=bool)
    out = []
    for i, j in np.argwhere(mask).tolist():
        if seen[i, j]:
            continue
        seen[i, j] = True
        stack, part = [(i, j)], []
        while stack:
            a, b = stack.pop()
            part.append((a, b))
            for di, dj in _STEPS:
                x, y = a + di, b + dj
                if 0 <= x < mask.shape[0] and 0 <= y < mask.shape[1] and mask[x, y] and not seen[x, y]:
                    seen[x, y] = True
                    stack.append((x, y))
        out.append(sorted(part))
    return out


def _find(parent: dict[int, int], k: int) -> int:
    while parent[k] != k:
        parent[k] = parent[parent[k]]
        k = parent[k]
    return k


def _merge(parts: list[list[tuple[int, int]]], distance: np.ndarray, touching: list[list[int]], depths: list[int],
           grid_size: float) -> dict[int, int]:
    """Rule 5: union-find parents over the components."""
    parent = {k: k for k in range(len(parts))}
    area = {k: len(part) * grid_size * grid_size for k, part in enumerate(parts)}
    peak = {k: max(float(distance[i, j]) for i, j in part) for k, part in enumerate(parts)}
    for rooms in touching:  # a candidate between more than two components can't be one door: keep them together
        for other in rooms[2:]:
            _union(parent, area, peak, rooms[0], other)
    while True:
        weak = sorted((area[k], k) for k in area if area[k] < MIN_ROOM_AREA or peak[k] < MIN_PEAK)
        for _, k in weak:
            # the neighbour through the shortest candidate: a short pinch is the least door-like
            options = [(depth, -area[r], r) for rooms, depth in zip(touching, depths, strict=True)
                       if k in {_find(parent, room) for room in rooms}
                       for r in {_find(parent, room) for room in rooms} - {k}]
            if options:
                _union(parent, area, peak, k, min(options)[2])
                break
        else:
            return parent


def _union(parent: dict[int, int], area: dict[int, float], peak: dict[int, float], a: int, b: int) -> None:
    ra, rb = _find(parent, a), _find(parent, b)
    if ra == rb:
        return
    keep, gone = (ra, rb) if (area[ra], -ra) >= (area[rb], -rb) else (rb, ra)
    parent[gone] = keep
    area[keep] += area.pop(gone)
    peak[keep] = max(peak[keep], peak.pop(gone))


def _assign_doors(label: np.ndarray, candidates: list[list[tuple[int, int]]]) -> list[tuple[int, int, tuple[int, int], int]]:
    """Rule 6: give every candidate cell a room (in place, in ``label``); the doorways found (room a, room b,
    middle cell, depth)."""
    doorways = []
    for run in candidates:
        cells = set(run)
        queue = deque(sorted((int(label[i + di, j + dj]), (i, j)) for i, j in run for di, dj in _STEPS
                             if label[i + di, j + dj] >= 0 and (i + di, j + dj) not in cells))
        rooms = sorted({room for room, _ in queue})
        if not rooms:
            continue  # an island of candidates (the grid is one passage): a room of its own, numbered later
        owner: dict[tuple[int, int], int] = {}
        while queue:
            room, (i, j) = queue.popleft()
            if (i, j) in owner:
                continue
            owner[(i, j)] = room
            for di, dj in _STEPS:
                nxt = (i + di, j + dj)
                if nxt in cells and nxt not in owner:
                    queue.append((room, nxt))
        for (i, j), room in owner.items():
            label[i, j] = room
        if len(rooms) == 2:
            doorways.append((rooms[0], rooms[1], run[len(run) // 2], len(run)))
    return doorways
