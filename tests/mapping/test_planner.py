"""A* and geodesics over the reachable grid: real scenes and hand-made grids; cut_path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsgon_local.mapping.grid import ReachableGrid, UnreachableGoalError, cut_movement, cut_path, path_length, radius_cut

SCENES = ["FloorPlan1", "FloorPlan8", "FloorPlan15", "FloorPlan301", "FloorPlan329"]
PAIRS_PER_SCENE = 25
G = 0.25


def _cell(grid: ReachableGrid, point: tuple[float, float]) -> tuple[int, int]:
    return (round(point[0] / grid.grid_size), round(point[1] / grid.grid_size))


def _assert_grid_path(grid: ReachableGrid, path: list[tuple[float, float]]) -> None:
    cells = {_cell(grid, p) for p in grid.points}
    for a, b in zip(path, path[1:], strict=False):
        ca, cb = _cell(grid, a), _cell(grid, b)
        assert ca in cells and cb in cells
        di, dj = cb[0] - ca[0], cb[1] - ca[1]
        assert max(abs(di), abs(dj)) == 1, (a, b)
        if di and dj:  # a diagonal step needs both side cells: no corner cutting
            assert (ca[0] + di, ca[1]) in cells and (ca[0], ca[1] + dj) in cells, (a, b)


@pytest.fixture(scope="module")
def grids(ithor_scenes) -> dict[str, ReachableGrid]:
    return {name: ReachableGrid(ithor_scenes[name].reachable, ithor_scenes[name].grid_size) for name in SCENES}


def _pairs(grid: ReachableGrid, seed: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(grid.points), size=(PAIRS_PER_SCENE, 2))
    return [(tuple(map(float, grid.points[i])), tuple(map(float, grid.points[j]))) for i, j in picks]


@pytest.mark.parametrize("name", SCENES)
def test_astar_on_real_scene(grids, name):
    grid = grids[name]
    index = {_cell(grid, p): k for k, p in enumerate(grid.points)}
    for seed_offset, (a, b) in enumerate(_pairs(grid, seed=SCENES.index(name))):
        forward = grid.path(a, b)
        backward = grid.path(b, a)
        assert forward[0] == a and forward[-1] == b, (seed_offset, a, b)
        assert backward[0] == b and backward[-1] == a
        _assert_grid_path(grid, forward)
        _assert_grid_path(grid, backward)
        length = path_length(forward)
        assert length >= math.hypot(b[0] - a[0], b[1] - a[1]) - 1e-9
        assert abs(length - path_length(backward)) < 1e-9
        geodesic = grid.geodesic_distances(a)
        assert abs(geodesic[index[_cell(grid, b)]] - length) < 1e-9
        assert geodesic[index[_cell(grid, a)]] == 0.0


@pytest.mark.parametrize("name", SCENES)
def test_geodesics_cover_the_loaded_component(grids, name):
    grid = grids[name]
    distances = grid.geodesic_distances(tuple(grid.points[0]))
    assert distances.shape == (len(grid.points),)
    assert np.isfinite(distances).all()  # the loader keeps one connected component
    # geodesic >= straight line, everywhere
    straight = np.hypot(grid.points[:, 0] - grid.points[0, 0], grid.points[:, 1] - grid.points[0, 1])
    assert (distances >= straight - 1e-9).all()


def test_path_to_itself(grids):
    grid = grids["FloorPlan1"]
    point = tuple(map(float, grid.points[5]))
    assert grid.path(point, point) == [point]


# ---------------------------------------------------------------- hand-made grids


def _points(cells) -> np.ndarray:
    return np.array(cells, dtype=float) * G


@pytest.fixture
def two_parts() -> ReachableGrid:
    left = [(i, j) for i in range(3) for j in range(3)]
    right = [(6, 0), (7, 0), (7, 1)]
    return ReachableGrid(_points(left + right), G)


def test_unreachable_goal(two_parts):
    with pytest.raises(UnreachableGoalError, match="unreachable") as info:
        two_parts.path((0.0, 0.0), (1.75, 0.25))
    message = str(info.value)
    assert "(1.75, 0.25)" in message and "(0.00, 0.00)" in message
    assert "different parts" in message


def test_geodesics_to_other_component_are_infinite(two_parts):
    distances = two_parts.geodesic_distances((0.0, 0.0))
    assert np.isfinite(distances[:9]).all()
    assert np.isinf(distances[9:]).all()
    assert distances[8] == pytest.approx(2 * math.sqrt(2) * G)  # (0,0) -> (2,2): two diagonals


@pytest.mark.parametrize("which", ["start", "goal"])
def test_point_far_off_the_grid(two_parts, which):
    far, on = (10.0, -5.0), (0.25, 0.25)
    start, goal = (far, on) if which == "start" else (on, far)
    with pytest.raises(UnreachableGoalError) as info:
        two_parts.path(start, goal)
    message = str(info.value)
    assert message.startswith(which)
    assert "(10.00, -5.00)" in message and "not on the reachable grid" in message
    assert "nearest reachable point (1.75, 0.00)" in message
    with pytest.raises(UnreachableGoalError, match="not on the reachable grid"):
        two_parts.geodesic_distances(far)


def test_point_slightly_off_the_grid_snaps(two_parts):
    path = two_parts.path((0.07, -0.1), (0.52, 0.55))
    assert path[0] == (0.0, 0.0) and path[-1] == (0.5, 0.5)
    # outside any reachable cell, but within 0.75 of a grid step of one
    path = two_parts.path((-0.15, 0.0), (0.0, 0.25))
    assert path[0] == (0.0, 0.0)


def test_nearest(two_parts):
    assert two_parts.nearest(0.0, 0.0) == (0.0, 0.0)
    assert two_parts.nearest(0.3, 0.45) == (0.25, 0.5)
    assert two_parts.nearest(10.0, -5.0) == (1.75, 0.0)
    assert two_parts.nearest(-3.0, 0.24) == (0.0, 0.25)
    x, z = two_parts.nearest(1.0, 0.1)
    assert isinstance(x, float) and isinstance(z, float)
    # a tie between (0.5, 0.0) and (0.5, 0.25): the first in (x, z) order wins
    assert two_parts.nearest(0.75, 0.125) == (0.5, 0.0)


def test_nearest_tie_ignores_input_order():
    grid = ReachableGrid(_points([(2, 1), (2, 0), (0, 0)]), G)
    assert grid.nearest(0.75, 0.125) == (0.5, 0.0)


def test_no_corner_cutting():
    # an L without (0, 1): the diagonal (0, 0) -> (1, 1) would cut that corner
    grid = ReachableGrid(_points([(0, 0), (1, 0), (1, 1)]), G)
    path = grid.path((0.0, 0.0), (0.25, 0.25))
    assert path == [(0.0, 0.0), (0.25, 0.0), (0.25, 0.25)]
    assert path_length(path) == pytest.approx(2 * G)
    full = ReachableGrid(_points([(0, 0), (1, 0), (0, 1), (1, 1)]), G)
    assert full.path((0.0, 0.0), (0.25, 0.25)) == [(0.0, 0.0), (0.25, 0.25)]


def test_path_around_a_wall():
    # a 5x5 room with a wall at i == 2 except a gap at j == 4
    cells = [(i, j) for i in range(5) for j in range(5) if i != 2 or j == 4]
    grid = ReachableGrid(_points(cells), G)
    path = grid.path((0.0, 0.0), (1.0, 0.0))
    _assert_grid_path(grid, path)
    assert (0.5, 1.0) in path  # through the gap
    # up 3 and one diagonal to (1, 4) (no cutting the wall's corner), 2 steps through the gap, and back
    expected = (2 * (3 + math.sqrt(2)) + 2) * G
    assert path_length(path) == pytest.approx(expected)
    assert grid.geodesic_distances((0.0, 0.0))[cells.index((4, 0))] == pytest.approx(expected)


def test_empty_grid():
    with pytest.raises(ValueError, match="empty"):
        ReachableGrid(np.zeros((0, 2)), G)


# ---------------------------------------------------------------- path_length and cut_path


def test_path_length():
    assert path_length([]) == 0.0
    assert path_length([(1.0, 1.0)]) == 0.0
    assert path_length([(0.0, 0.0), (0.25, 0.25), (0.25, 1.25)]) == pytest.approx(math.sqrt(2) * 0.25 + 1.0)


@pytest.fixture(scope="module")
def long_path(grids) -> list[tuple[float, float]]:
    grid = grids["FloorPlan301"]
    start = tuple(map(float, grid.points[0]))
    far = tuple(map(float, grid.points[int(np.argmax(grid.geodesic_distances(start)))]))
    path = grid.path(start, far)
    assert path_length(path) > 3.0
    return path


@pytest.mark.parametrize("metres", [1.2, 0.3, 0.36, 2.0, 2.5])
def test_cut_path(long_path, metres):
    cut = cut_path(long_path, metres)
    assert cut == long_path[: len(cut)]
    walked = path_length(cut)
    assert walked <= metres + 1e-9
    assert walked >= metres - math.sqrt(2) * G - 1e-9  # stops at most one diagonal short


def test_cut_path_edges(long_path):
    assert cut_path(long_path, 0.0) == long_path[:1]
    assert cut_path(long_path, 1e6) == long_path
    assert cut_path(long_path, path_length(long_path)) == long_path
    assert cut_path([], 1.0) == []
    exact = [(0.0, 0.0), (0.25, 0.0), (0.5, 0.0)]
    assert cut_path(exact, 0.5) == exact  # exactly the length: kept whole despite float round-off
    assert cut_path(exact, 0.49) == exact[:2]


@pytest.mark.parametrize("metres", [-0.01, -1.0])
def test_cut_path_negative(metres):
    with pytest.raises(ValueError, match="max_metres"):
        cut_path([(0.0, 0.0), (0.25, 0.0)], metres)


# ---------------------------------------------------------------- the constrained rules (issue 25)


def l_shaped_path() -> list[tuple[float, float]]:
    """A* on a one-cell-wide L: 1 m east along z = 0, then north along x = 1 m, to (1.0, 1.5)."""
    cells = [(i, 0) for i in range(5)] + [(4, j) for j in range(1, 7)]
    grid = ReachableGrid(np.array(cells, dtype=float) * G, G)
    path = grid.path((0.0, 0.0), (1.0, 1.5))
    assert path == [(i * G, 0.0) for i in range(5)] + [(1.0, j * G) for j in range(1, 7)]
    return path


def test_the_radius_rule_stops_at_the_last_point_inside_the_circle_and_the_path_rule_after_its_metres() -> None:
    path = l_shaped_path()
    # path rule: 1.0 m east, the next step would make 1.25 m of path > 1.2 m
    assert cut_movement(path, 1.2, "path")[-1] == (1.0, 0.0) == cut_path(path, 1.2)[-1]
    # radius rule: (1.0, 0.5) is 1.118 m from the start, (1.0, 0.75) 1.25 m: the first point outside the circle
    radius = cut_movement(path, 1.2, "radius")
    assert radius == path[:7] and radius[-1] == (1.0, 0.5) == radius_cut(path, 1.2)[-1]
    assert path_length(radius) == pytest.approx(1.5)  # more path than the path rule allows, never beyond 1.2 m
    assert cut_movement(path, None, "radius") == path == cut_movement(path, None, "path")  # unconstrained: whole


def test_the_radius_rule_stops_where_the_path_first_leaves_the_circle_even_if_it_comes_back() -> None:
    out_and_back = [(0.0, 0.0), (0.25, 0.0), (0.5, 0.0), (0.5, 0.25), (0.25, 0.25), (0.0, 0.25)]
    assert radius_cut(out_and_back, 0.5) == out_and_back[:3]  # (0.5, 0.25) is 0.56 m away: stop at (0.5, 0)
    assert radius_cut(out_and_back, 0.0) == out_and_back[:1] and radius_cut([], 1.2) == []
    assert radius_cut(out_and_back[:3], 0.5) == out_and_back[:3]  # exactly on the circle: kept


def test_a_bad_rule_or_radius_is_refused() -> None:
    with pytest.raises(ValueError, match="path or radius"):
        cut_movement(l_shaped_path(), 1.2, "circle")
    with pytest.raises(ValueError, match="radius must be >= 0"):
        radius_cut(l_shaped_path(), -1.0)


def test_distances_to_seeds_counts_each_seed_from_its_own_start_cost():
    # a 6 x 1 corridor: x = 0 .. 1.25 m
    grid = ReachableGrid(np.array([[0.25 * i, 0.0] for i in range(6)]), 0.25)
    one = grid.distances_to(np.array([[0.0, 0.0]]), np.array([0.0]))
    assert one.tolist() == grid.geodesic_distances((0.0, 0.0)).tolist()  # one seed at 0: the plain geodesics
    # two seeds: one at x=0 costing 1.0 m, one at x=1.25 costing 0.1 m; each point takes the cheaper way
    both = grid.distances_to(np.array([[0.0, 0.0], [1.25, 0.0]]), np.array([1.0, 0.1]))
    assert both == pytest.approx([1.0, 1.1, 0.85, 0.6, 0.35, 0.1])
    with pytest.raises(ValueError):
        grid.distances_to(np.array([[0.0, 0.0]]), np.array([0.0, 1.0]))
    with pytest.raises(UnreachableGoalError, match="seed"):
        grid.distances_to(np.array([[9.0, 9.0]]), np.array([0.0]))
