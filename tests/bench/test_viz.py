"""The episode map: the target's instances marked as the evaluator's view, each step's goal numbered where it was."""

from __future__ import annotations

import numpy as np
from PIL import Image

from hsgon_local.bench.viz import GOAL_COLOUR, TARGET_COLOUR, _MapCanvas, scene_map
from hsgon_local.world.scenes import load_scenes


def pixels_near(image: Image.Image, centre: tuple[float, float], colour: tuple[int, int, int], radius: int = 9) -> int:
    array = np.asarray(image.convert("RGB")).astype(int)
    u, v = int(round(centre[0])), int(round(centre[1]))
    patch = array[max(0, v - radius): v + radius + 1, max(0, u - radius): u + radius + 1]
    return int((patch == colour).all(axis=2).sum())


def test_the_map_marks_every_target_instance_and_numbers_each_goal() -> None:
    scene = load_scenes(None)["DemoKitchen"]
    instances = scene.objects_of_type("Bread")
    assert instances
    points = [tuple(float(v) for v in scene.reachable[i]) for i in (0, len(scene.reachable) // 2)]
    steps = [{"step": i + 1, "kind": "workspace", "target_point": list(p), "success": i == 1,
              "goal": {"id": f"ws_{i}", "name": "countertop", "score": 0.5}} for i, p in enumerate(points)]
    image = scene_map(scene, target="Bread", steps=steps)
    canvas = _MapCanvas(scene)  # the same projection the map used
    for obj in instances:
        assert pixels_near(image, canvas.px(obj.aabb_center[0], obj.aabb_center[2]), TARGET_COLOUR) > 10
    for point in points:
        assert pixels_near(image, canvas.px(*point), GOAL_COLOUR) > 20
    plain = scene_map(scene, target="Bread")
    for point in points:  # without steps there is no goal marker there
        assert pixels_near(plain, canvas.px(*point), GOAL_COLOUR) == 0
    # the caption says whose view the target marks are (evaluator's) in red along the top
    top = np.asarray(image.convert("RGB"))[:14].astype(int)
    reddish = (top[..., 0] > 150) & (top[..., 1] < 120) & (top[..., 2] < 120)  # anti-aliased red text
    assert reddish.sum() > 50


def test_the_map_without_a_target_has_no_target_marks() -> None:
    scene = load_scenes(None)["DemoKitchen"]
    image = np.asarray(scene_map(scene).convert("RGB"))
    assert (image == TARGET_COLOUR).all(axis=2).sum() == 0
