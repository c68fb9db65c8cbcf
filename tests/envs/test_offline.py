"""The offline environment over real iTHOR scenes: reset, sensing, turning, walking, the frame cache."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.mapping.grid import cut_path, path_length
from hsgon_local.types import Intrinsics, Pose
from hsgon_local.world.scenes import SceneError

INTRINSICS = Intrinsics(width=96, height=72, vfov_deg=90.0)  # not square, so (H, W) order shows


@pytest.fixture
def env(ithor_scenes) -> OfflineEnvironment:
    return OfflineEnvironment(ithor_scenes, INTRINSICS)


def _on_grid(env: OfflineEnvironment) -> bool:
    return bool(np.any(np.all(np.abs(env.scene.reachable - [env.pose.x, env.pose.z]) < 1e-9, axis=1)))


def _yaw_difference(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _far_point(env: OfflineEnvironment) -> tuple[float, float]:
    distances = env.grid.geodesic_distances(env.pose.xz)
    return tuple(map(float, env.scene.reachable[int(np.argmax(distances))]))


@pytest.mark.parametrize("name", ["FloorPlan1", "FloorPlan301"])
def test_reset_puts_agent_at_start(env, ithor_scenes, name):
    observation = env.reset(name)
    start = ithor_scenes[name].agent_start
    assert env.scene is ithor_scenes[name]
    assert env.pose == start
    assert observation.pose == start
    assert _on_grid(env)
    assert env.distance_walked == 0.0


def test_reset_snaps_a_pose_onto_the_grid(env):
    env.reset("FloorPlan1")
    x, z = env.scene.reachable[10]
    env.reset("FloorPlan1", Pose(x + 0.08, 0.9, z - 0.06, yaw=400.0, horizon=30.0))
    assert env.pose.xz == (x, z)
    assert env.pose.yaw == 40.0 and env.pose.horizon == 30.0


def test_observe(env):
    observation = env.reset("FloorPlan1")
    h, w = INTRINSICS.height, INTRINSICS.width
    assert observation.rgb.shape == (h, w, 3) and observation.rgb.dtype == np.uint8
    assert observation.depth.shape == (h, w) and observation.depth.dtype == np.float32
    truth = observation.ground_truth
    assert truth is not None
    assert truth.instance_mask.shape == (h, w)
    assert np.issubdtype(truth.instance_mask.dtype, np.integer)
    n = len(env.scene.objects)
    assert len(truth.object_ids) == len(truth.object_types) == len(truth.parent_types) == n
    assert truth.instance_mask.min() >= -1 and truth.instance_mask.max() < n
    assert (truth.instance_mask >= 0).any()  # the start view sees some object
    assert np.isfinite(observation.depth).all() and (observation.depth >= 0).all()
    assert observation.intrinsics == INTRINSICS
    assert observation.pose == env.pose


def test_ground_truth_names_objects_in_scene_order(env):
    truth = env.reset("FloorPlan1").ground_truth
    assert truth.object_ids == [o.id for o in env.scene.objects]
    apple = truth.object_ids.index(env.scene.objects_of_type("Apple")[0].id)
    assert truth.object_types[apple] == "Apple"
    assert truth.parent_types[apple] == "CounterTop"


def test_rotate(env):
    env.reset("FloorPlan1")
    yaw0 = env.pose.yaw
    position = (env.pose.x, env.pose.y, env.pose.z)
    observation = env.rotate(30)
    assert env.pose.yaw == pytest.approx((yaw0 + 30) % 360)
    assert observation.pose == env.pose
    assert (env.pose.x, env.pose.y, env.pose.z) == position
    env.rotate(-60)
    assert env.pose.yaw == pytest.approx((yaw0 - 30) % 360)
    env.rotate(30)
    for _ in range(12):
        env.rotate(30)
        assert 0.0 <= env.pose.yaw < 360.0
    assert _yaw_difference(env.pose.yaw, yaw0) < 1e-9
    assert env.distance_walked == 0.0


@pytest.mark.parametrize(("dx", "dz", "yaw"), [(0.0, 2.0, 0.0), (2.0, 0.0, 90.0), (0.0, -2.0, 180.0), (-2.0, 0.0, 270.0)])
def test_look_at_axes(env, dx, dz, yaw):
    env.reset("FloorPlan1")
    env.look_at(env.pose.x + dx, env.pose.z + dz)
    assert _yaw_difference(env.pose.yaw, yaw) < 1e-9


def test_look_at_points(env):
    env.reset("FloorPlan301")
    rng = np.random.default_rng(3)
    position = env.pose.xz
    for _ in range(20):
        x, z = rng.uniform(-3, 3, size=2)
        observation = env.look_at(float(x), float(z))
        expected = math.degrees(math.atan2(x - position[0], z - position[1])) % 360.0
        assert _yaw_difference(env.pose.yaw, expected) <= 0.5 + 1e-9  # whole degrees
        assert env.pose.xz == position
        assert observation.pose == env.pose
    yaw = env.pose.yaw
    env.look_at(*position)  # its own position: nothing to face, keeps the yaw
    assert env.pose.yaw == yaw


def test_look_at_an_object(env):
    env.reset("FloorPlan1")
    apple = env.scene.objects_of_type("Apple")[0]
    env.look_at(apple.position[0], apple.position[2])
    dx, dz = apple.position[0] - env.pose.x, apple.position[2] - env.pose.z
    assert _yaw_difference(env.pose.yaw, math.degrees(math.atan2(dx, dz))) <= 0.5 + 1e-9


def test_follow_path_cut(env):
    env.reset("FloorPlan301")
    path = env.grid.path(env.pose.xz, _far_point(env))
    assert path_length(path) > 2.5
    expected = cut_path(path, 1.2)
    walked = env.follow_path(path, max_metres=1.2)
    assert walked <= 1.2 + 1e-9
    assert walked == pytest.approx(path_length(expected))
    assert env.pose.xz == expected[-1]
    assert _on_grid(env)
    assert env.distance_walked == pytest.approx(walked)
    # keep going from where it stopped
    rest = env.grid.path(env.pose.xz, path[-1])
    walked2 = env.follow_path(cut_path(rest, 1.2))
    assert walked2 <= 1.2 + 1e-9
    assert env.distance_walked == pytest.approx(walked + walked2)
    env.follow_path(env.grid.path(env.pose.xz, path[-1]))
    assert env.pose.xz == path[-1]
    assert env.distance_walked == pytest.approx(path_length(path))
    assert env.follow_path([]) == 0.0
    assert env.follow_path([env.pose.xz]) == 0.0
    assert env.distance_walked == pytest.approx(path_length(path))


def test_follow_path_keeps_yaw_and_reset_zeroes_distance(env):
    env.reset("FloorPlan1")
    env.rotate(30)
    yaw = env.pose.yaw
    env.follow_path(env.grid.path(env.pose.xz, _far_point(env)), max_metres=1.2)
    assert env.pose.yaw == yaw
    assert env.distance_walked > 0
    env.reset("FloorPlan1")
    assert env.distance_walked == 0.0
    assert env.pose == env.scene.agent_start


def test_frame_cache(env):
    first = env.reset("FloorPlan1")
    rendered = env.frames_rendered
    again = env.observe()
    assert env.frames_rendered == rendered
    np.testing.assert_array_equal(first.rgb, again.rgb)
    np.testing.assert_array_equal(first.depth, again.depth)
    np.testing.assert_array_equal(first.ground_truth.instance_mask, again.ground_truth.instance_mask)
    turned = env.rotate(90)
    assert env.frames_rendered == rendered + 1
    assert not np.array_equal(turned.rgb, first.rgb)
    back = env.rotate(-90)
    assert env.frames_rendered == rendered + 1  # the start pose again: from the cache
    np.testing.assert_array_equal(back.rgb, first.rgb)
    np.testing.assert_array_equal(back.depth, first.depth)
    np.testing.assert_array_equal(back.ground_truth.instance_mask, first.ground_truth.instance_mask)


def test_cached_frame_matches_a_fresh_render(ithor_scenes):
    cached = OfflineEnvironment(ithor_scenes, INTRINSICS)
    cached.reset("FloorPlan1")
    cached.rotate(90)
    repeat = cached.rotate(-90)
    fresh = OfflineEnvironment(ithor_scenes, INTRINSICS, cache_bytes=0).reset("FloorPlan1")
    np.testing.assert_array_equal(repeat.rgb, fresh.rgb)
    np.testing.assert_array_equal(repeat.depth, fresh.depth)


FRAME_BYTES = 96 * 72 * (3 + 4 + 4)  # rgb, depth and instance of one INTRINSICS frame


def test_the_frame_cache_is_bounded_by_bytes_and_drops_the_least_recently_used(ithor_scenes):
    env = OfflineEnvironment(ithor_scenes, INTRINSICS, cache_bytes=3 * FRAME_BYTES)
    env.reset("FloorPlan1")
    for _ in range(5):  # six different yaws: twice what the cache holds
        env.rotate(60)
    assert env.frames_rendered == 6 and len(env.frames) == 3 and env.frames.bytes == 3 * FRAME_BYTES
    rendered = env.frames_rendered
    env.rotate(-60)  # the last three yaws are kept
    env.rotate(-60)
    assert env.frames_rendered == rendered
    env.rotate(-60)  # the fourth newest was dropped
    assert env.frames_rendered == rendered + 1 and len(env.frames) == 3 and env.frames.bytes <= 3 * FRAME_BYTES


def test_the_frame_cache_keeps_scenes_apart_and_its_frames_read_only(ithor_scenes):
    kitchens = [set(map(tuple, ithor_scenes[name].reachable)) for name in ("FloorPlan1", "FloorPlan2")]
    x, z = sorted(kitchens[0] & kitchens[1])[0]
    pose = Pose(x, 0.9, z, 0.0, 30.0)
    env = OfflineEnvironment(ithor_scenes, INTRINSICS)
    first = env.reset("FloorPlan1", pose)
    other = env.reset("FloorPlan2", pose)  # the same pose in another scene is another frame
    assert env.frames_rendered == 2 and not np.array_equal(first.rgb, other.rgb)
    again = env.reset("FloorPlan1", pose)  # kept across the change of scene
    assert env.frames_rendered == 2
    np.testing.assert_array_equal(again.rgb, first.rgb)
    with pytest.raises(ValueError, match="read-only"):
        again.depth[0, 0] = 0.0  # a holder changing a cached frame would change it for everyone


def test_a_frame_bigger_than_the_cache_is_not_kept(ithor_scenes):
    env = OfflineEnvironment(ithor_scenes, INTRINSICS, cache_bytes=FRAME_BYTES - 1)
    env.reset("FloorPlan1")
    env.observe()
    assert env.frames_rendered == 2 and len(env.frames) == 0 and env.frames.bytes == 0


def test_the_frame_cache_refuses_a_negative_size(ithor_scenes):
    with pytest.raises(ValueError, match="frame cache.*>= 0"):
        OfflineEnvironment(ithor_scenes, INTRINSICS, cache_bytes=-1)


def test_unknown_scene(env):
    with pytest.raises(SceneError, match="'FloorPlan999'"):
        env.reset("FloorPlan999")


def test_before_reset(env):
    with pytest.raises(RuntimeError, match="reset"):
        env.pose  # noqa: B018
    with pytest.raises(RuntimeError, match="reset"):
        env.scene  # noqa: B018


def test_a_step_off_the_reachable_grid_is_refused_and_ends_the_walk_there(env):
    """The observed map's paths are the agent's own: the world refuses a step onto a point that is not reachable
    (or one cutting a corner), ends the walk at the last point reached, and records the refusal."""
    env.reset("FloorPlan1")
    start = env.pose.xz
    cells = set(env.grid.cells)
    size = env.grid.grid_size
    step = next((dx, dz) for dx, dz in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if env.grid.cell_of(start[0] + dx * size, start[1] + dz * size) in cells)
    inside = (start[0] + step[0] * size, start[1] + step[1] * size)
    outside = next((inside[0] + k * step[0] * size, inside[1] + k * step[1] * size) for k in range(1, 200)
                   if env.grid.cell_of(inside[0] + k * step[0] * size, inside[1] + k * step[1] * size) not in cells)
    path = [start, inside]
    while path[-1] != outside:
        path.append((path[-1][0] + step[0] * size, path[-1][1] + step[1] * size))
    walked = env.follow_path(path)
    assert env.refusals == [(path[-2], outside)]
    assert env.pose.xz == path[-2] and walked == pytest.approx(path_length(path[:-1]))
