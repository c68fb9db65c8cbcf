"""Camera geometry: intrinsics, back-projection of known depths, projection as its inverse.

Expectations are computed by hand from AI2-THOR's conventions (y up, yaw 0 looks to +z,
yaw 90 to +x, positive horizon looks down; the camera sits 0.675 m above the agent).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsgon_local.types import CAMERA_HEIGHT, Intrinsics, Pose
from hsgon_local.types.geometry import (
    backproject,
    box_intersection,
    box_iou,
    box_mask,
    camera_rotation,
    camera_to_world,
    pixel_rays_camera,
    project_points,
)

YAWS = [0.0, 45.0, 90.0, 180.0, 270.0]
HORIZONS = [0.0, 30.0, -20.0]


def forward_axis(yaw: float, horizon: float) -> np.ndarray:
    """Hand formula: horizontal heading (sin yaw, cos yaw) tilted down by the horizon."""
    y, h = math.radians(yaw), math.radians(horizon)
    return np.array([math.sin(y) * math.cos(h), -math.sin(h), math.cos(y) * math.cos(h)])


def right_axis(yaw: float) -> np.ndarray:
    y = math.radians(yaw)
    return np.array([math.cos(y), 0.0, -math.sin(y)])


def up_axis(yaw: float, horizon: float) -> np.ndarray:
    y, h = math.radians(yaw), math.radians(horizon)
    return np.array([math.sin(y) * math.sin(h), math.cos(h), math.cos(y) * math.sin(h)])


# ---------------------------------------------------------------- intrinsics


def test_intrinsics_matrix_224_fov90():
    k = Intrinsics(224, 224, 90.0).matrix()
    expected = np.array([[112.0, 0.0, 112.0], [0.0, 112.0, 112.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(k, expected, atol=1e-9)


def test_intrinsics_non_square_image_keeps_square_pixels():
    intr = Intrinsics(320, 240, 60.0)
    fy = 120.0 / math.tan(math.radians(30.0))
    assert intr.fy == pytest.approx(fy)
    assert intr.fx == pytest.approx(fy)
    assert (intr.cx, intr.cy) == (160.0, 120.0)


@pytest.mark.parametrize("kwargs", [{"width": 0}, {"height": -1}, {"vfov_deg": 0.5}, {"vfov_deg": 179.0}])
def test_intrinsics_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        Intrinsics(**kwargs)


# ---------------------------------------------------------------- rotation and pose


@pytest.mark.parametrize("yaw", YAWS)
@pytest.mark.parametrize("horizon", HORIZONS)
def test_camera_rotation_axes_match_hand_formulae(yaw, horizon):
    rotation = camera_rotation(yaw, horizon)
    np.testing.assert_allclose(rotation[:, 0], right_axis(yaw), atol=1e-12)
    np.testing.assert_allclose(rotation[:, 1], up_axis(yaw, horizon), atol=1e-12)
    np.testing.assert_allclose(rotation[:, 2], forward_axis(yaw, horizon), atol=1e-12)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)


def test_cardinal_headings():
    np.testing.assert_allclose(camera_rotation(0, 0)[:, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(camera_rotation(90, 0)[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(camera_rotation(180, 0)[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(camera_rotation(270, 0)[:, 2], [-1, 0, 0], atol=1e-12)
    # positive horizon looks down
    assert camera_rotation(0, 30)[1, 2] == pytest.approx(-0.5)


def test_camera_to_world_translation_is_camera_position():
    pose = Pose(1.0, 0.9, -2.0, 90.0, 30.0)
    transform = camera_to_world(pose)
    np.testing.assert_allclose(transform[:3, 3], [1.0, 0.9 + CAMERA_HEIGHT, -2.0])
    np.testing.assert_allclose(transform[3], [0, 0, 0, 1])


# ---------------------------------------------------------------- back-projection


@pytest.mark.parametrize("yaw", YAWS)
@pytest.mark.parametrize("horizon", HORIZONS)
def test_centre_pixel_of_constant_depth_lands_on_forward_axis(yaw, horizon):
    # An odd image size puts a pixel centre exactly on the optical axis.
    intr = Intrinsics(225, 225, 90.0)
    depth = np.full((225, 225), 2.0, dtype=np.float32)
    pose = Pose(0.5, 0.9, -1.25, yaw, horizon)
    mask = np.zeros((225, 225), dtype=bool)
    mask[112, 112] = True
    points = backproject(depth, pose, intr, mask)
    assert points.shape == (1, 3)
    camera = np.array([0.5, 0.9 + CAMERA_HEIGHT, -1.25])
    np.testing.assert_allclose(points[0], camera + 2.0 * forward_axis(yaw, horizon), atol=1e-9)


def test_horizon_30_yaw_0_point_by_hand():
    intr = Intrinsics(225, 225, 90.0)
    depth = np.full((225, 225), 2.0)
    mask = np.zeros((225, 225), dtype=bool)
    mask[112, 112] = True
    point = backproject(depth, Pose(0.0, 0.9, 0.0, 0.0, 30.0), intr, mask)[0]
    # 2 m along a ray 30 degrees below +z: down 1.0, ahead 2 cos 30
    np.testing.assert_allclose(point, [0.0, 0.9 + 0.675 - 1.0, math.sqrt(3.0)], atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 90.0, 270.0])
def test_off_centre_pixels_224(yaw):
    """224 x 224, fov 90 (f = 112): pixel (u, v) has centre offset ((u + 0.5 - 112)/112, -(v + 0.5 - 112)/112)."""
    intr = Intrinsics()
    depth = np.full((224, 224), 1.5)
    pose = Pose(-1.0, 0.9, 2.0, yaw, 30.0)
    camera = np.array(pose.camera_position)
    for u, v in [(0, 0), (111, 111), (223, 50), (10, 200)]:
        mask = np.zeros((224, 224), dtype=bool)
        mask[v, u] = True
        du, dv = (u + 0.5 - 112) / 112, -(v + 0.5 - 112) / 112
        expected = camera + 1.5 * (forward_axis(yaw, 30.0) + du * right_axis(yaw) + dv * up_axis(yaw, 30.0))
        np.testing.assert_allclose(backproject(depth, pose, intr, mask)[0], expected, atol=1e-9)


def test_yaw_90_left_and_right_edges():
    # Looking +x at horizon 0, the right half of the image lies towards -z, the top half up.
    intr = Intrinsics(225, 225, 90.0)
    depth = np.full((225, 225), 1.0)
    pose = Pose(0.0, 0.0, 0.0, 90.0, 0.0)
    points = backproject(depth, pose, intr)
    grid = points.reshape(225, 225, 3)
    assert grid[112, 224, 2] < -0.9 and grid[112, 0, 2] > 0.9
    assert grid[0, 112, 1] > CAMERA_HEIGHT + 0.9 and grid[224, 112, 1] < CAMERA_HEIGHT - 0.9
    np.testing.assert_allclose(grid[:, :, 0], 1.0, atol=1e-9)  # depth is the forward (x) distance


def test_invalid_depth_and_max_depth_are_dropped():
    intr = Intrinsics(4, 4, 90.0)
    depth = np.array(
        [[1.0, 0.0, -1.0, np.nan], [np.inf, 2.0, 3.0, 1.0], [1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]], dtype=np.float32
    )
    pose = Pose(0, 0, 0)
    assert len(backproject(depth, pose, intr)) == 16 - 4
    assert len(backproject(depth, pose, intr, max_depth=1.2)) == 16 - 4 - 2  # 2.0 and 3.0 beyond range
    assert len(backproject(depth, pose, intr, max_depth=2.0)) == 16 - 4 - 1  # 2.0 is kept (inclusive)
    mask = np.zeros((4, 4), dtype=bool)
    mask[0, :] = True
    assert len(backproject(depth, pose, intr, mask)) == 1
    assert backproject(np.zeros((4, 4)), pose, intr).shape == (0, 3)


def test_pixel_rays_camera_matches_backprojection_at_unit_depth():
    intr = Intrinsics(8, 6, 70.0)
    rays = pixel_rays_camera(intr)
    pose = Pose(0.0, -CAMERA_HEIGHT, 0.0)  # camera at the origin with the identity rotation
    points = backproject(np.ones((6, 8)), pose, intr)
    np.testing.assert_allclose(points, rays.reshape(-1, 3), atol=1e-12)
    np.testing.assert_allclose(rays[..., 2], 1.0)


# ---------------------------------------------------------------- projection


@pytest.mark.parametrize("yaw", YAWS)
@pytest.mark.parametrize("horizon", HORIZONS)
def test_project_points_inverts_backproject(yaw, horizon):
    rng = np.random.default_rng(7)
    intr = Intrinsics(64, 48, 75.0)
    depth = rng.uniform(0.3, 5.0, size=(48, 64))
    pose = Pose(1.25, 0.9, -0.5, yaw, horizon)
    points = backproject(depth, pose, intr)
    pixels, forward = project_points(points, pose, intr)
    vs, us = np.nonzero(np.ones((48, 64), dtype=bool))
    np.testing.assert_allclose(pixels[:, 0], us + 0.5, atol=1e-9)
    np.testing.assert_allclose(pixels[:, 1], vs + 0.5, atol=1e-9)
    np.testing.assert_allclose(forward, depth[vs, us], atol=1e-9)


def test_project_known_world_point():
    # A point 2 m straight ahead of a yaw-90 camera projects to the image centre at depth 2.
    intr = Intrinsics()
    pose = Pose(0.0, 0.9, 0.0, 90.0, 0.0)
    pixels, forward = project_points(np.array([[2.0, 0.9 + CAMERA_HEIGHT, 0.0]]), pose, intr)
    np.testing.assert_allclose(pixels[0], [112.0, 112.0], atol=1e-9)
    assert forward[0] == pytest.approx(2.0)
    # behind the camera: negative forward depth
    _, behind = project_points(np.array([[-1.0, 0.9 + CAMERA_HEIGHT, 0.0]]), pose, intr)
    assert behind[0] == pytest.approx(-1.0)


# ---------------------------------------------------------------- boxes


def test_box_mask_clips_and_is_exclusive():
    mask = box_mask((5, 6), (-2, 1, 3, 10))
    assert mask.shape == (5, 6)
    assert mask.sum() == 3 * 4
    assert mask[1:5, 0:3].all() and not mask[0].any() and not mask[:, 3:].any()


def test_box_intersection_and_iou():
    assert box_intersection((0, 0, 10, 10), (5, 5, 15, 15)) == 25.0
    assert box_intersection((0, 0, 10, 10), (10, 0, 20, 10)) == 0.0  # touching edges: x2 exclusive
    assert box_iou((0, 0, 10, 10), (5, 5, 15, 15)) == pytest.approx(25 / 175)
    assert box_iou((0, 0, 4, 4), (0, 0, 4, 4)) == pytest.approx(1.0)


# ---------------------------------------------------------------- a real rendered frame


def test_real_frame_points_lie_on_the_drawn_boxes(ithor_scenes):
    """Back-projected instance pixels of a rendered FloorPlan1 frame lie on the boxes the renderer drew."""
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.world.render import object_box

    scene = ithor_scenes["FloorPlan1"]
    env = OfflineEnvironment(ithor_scenes)
    checked = 0
    for yaw in (0.0, 90.0, 180.0, 270.0):
        obs = env.reset("FloorPlan1", Pose(scene.agent_start.x, scene.agent_start.y, scene.agent_start.z, yaw, 30.0))
        truth = obs.ground_truth
        assert truth is not None
        for index in np.unique(truth.instance_mask[truth.instance_mask >= 0]):
            mask = truth.instance_mask == index
            if mask.sum() < 50:
                continue
            points = backproject(obs.depth, obs.pose, obs.intrinsics, mask)
            centre, axes, half = object_box(scene.objects[int(index)])
            local = np.abs((points - centre) @ axes)
            inside = np.all(local <= half + 0.03, axis=1)
            assert inside.mean() > 0.97, (scene.objects[int(index)].type, inside.mean())
            checked += 1
    assert checked >= 10


def test_backproject_image_is_backproject_of_every_pixel_kept_image_shaped() -> None:
    from hsgon_local.types.geometry import backproject_image

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.2, 6.0, (40, 50)).astype(np.float32)
    depth[:4, :6], depth[7, 7], depth[8, 8] = 0.0, np.nan, -1.0
    pose, intrinsics = Pose(0.5, 0.9, -1.0, 211.0, 30.0), Intrinsics(50, 40, 70.0)
    for max_depth in (None, 3.0):
        points, valid = backproject_image(depth, pose, intrinsics, max_depth)
        assert points.shape == (40, 50, 3) and np.isnan(points[~valid]).all()
        assert np.abs(points[valid] - backproject(depth, pose, intrinsics, max_depth=max_depth)).max() < 1e-9
    assert valid.sum() == int(((depth > 0) & (depth <= 3.0)).sum())
