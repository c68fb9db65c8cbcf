"""Pictures for people: a top-down map of a scene (with an episode's path) and the scene graph.

Pillow only. The map is drawn in metres: x to the right, z up (north), as seen from above. The target's
instances are the evaluator's view (the scene file's truth, which the agent never had) and are labelled as
such; each movement's goal is numbered in the order the agent chose it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types import Pose
from hsgon_local.types.vocabulary import STRUCTURAL_TYPES
from hsgon_local.world.render import type_colour
from hsgon_local.world.scenes import Scene

PIXELS_PER_METRE = 100
MARGIN = 30


class _MapCanvas:
    def __init__(self, scene: Scene, scale: int = PIXELS_PER_METRE) -> None:
        self.scene, self.scale = scene, scale
        self.x0, self.z1 = scene.bounds_min[0], scene.bounds_max[2]
        width = int((scene.bounds_max[0] - scene.bounds_min[0]) * scale) + 2 * MARGIN
        height = int((scene.bounds_max[2] - scene.bounds_min[2]) * scale) + 2 * MARGIN
        self.image = Image.new("RGB", (width, height), (250, 250, 248))
        self.draw = ImageDraw.Draw(self.image)

    def px(self, x: float, z: float) -> tuple[float, float]:
        return (MARGIN + (x - self.x0) * self.scale, MARGIN + (self.z1 - z) * self.scale)

    def rect(self, cx: float, cz: float, sx: float, sz: float, **style: object) -> None:
        (a, b), (c, d) = self.px(cx - sx / 2, cz + sz / 2), self.px(cx + sx / 2, cz - sz / 2)
        self.draw.rectangle([a, b, max(a + 1, c), max(b + 1, d)], **style)  # type: ignore[arg-type]

    def dot(self, x: float, z: float, radius: float, **style: object) -> None:
        u, v = self.px(x, z)
        self.draw.ellipse([u - radius, v - radius, u + radius, v + radius], **style)  # type: ignore[arg-type]

    def label(self, x: float, z: float, text: str, fill: tuple[int, int, int] = (20, 20, 20)) -> None:
        self.draw.text(self.px(x, z), text, fill=fill)


TARGET_COLOUR = (200, 0, 0)
GOAL_COLOUR = (120, 0, 160)


def scene_map(
    scene: Scene,
    path: Sequence[tuple[float, float]] = (),
    graph: HierarchicalSceneGraph | None = None,
    target: str | None = None,
    start: Pose | None = None,
    steps: Sequence[Mapping[str, Any]] = (),
    success_distance: float = 1.2,
) -> Image.Image:
    """Top-down map: reachable grid, object boxes (labelled), the start, an optional path, the graph's
    workspaces with their ids, the target's instances (the evaluator's view: a ring of the success distance
    around each) and each step's goal numbered (``steps``: an episode result's step records)."""
    canvas = _MapCanvas(scene)
    bounds_min, bounds_max = scene.bounds_min, scene.bounds_max
    centre = ((bounds_min[0] + bounds_max[0]) / 2, (bounds_min[2] + bounds_max[2]) / 2)
    canvas.rect(*centre, bounds_max[0] - bounds_min[0], bounds_max[2] - bounds_min[2], outline=(90, 90, 90), width=2)
    for x, z in scene.reachable:
        canvas.dot(x, z, 2, fill=(170, 200, 235))
    big_first = sorted(scene.objects, key=lambda o: -o.aabb_size[0] * o.aabb_size[2])
    for obj in big_first:
        if obj.type in ("Floor",):
            continue
        colour = type_colour(obj.type)
        outline = (220, 0, 0) if obj.type == target else tuple(int(c * 0.6) for c in colour)
        canvas.rect(obj.aabb_center[0], obj.aabb_center[2], obj.aabb_size[0], obj.aabb_size[2],
                    fill=colour, outline=outline, width=3 if obj.type == target else 1)
    for obj in scene.objects:
        if obj.type not in STRUCTURAL_TYPES or obj.type == "CounterTop":
            canvas.label(obj.aabb_center[0] - 0.1, obj.aabb_center[2], obj.type,
                         fill=(200, 0, 0) if obj.type == target else (30, 30, 30))
    if graph is not None:
        for ws in graph.workspaces.values():
            canvas.dot(ws.position[0], ws.position[2], 6, outline=(0, 120, 0), width=2)
            canvas.label(ws.position[0] + 0.07, ws.position[2] + 0.1, ws.key, fill=(0, 110, 0))
    if len(path) > 1:
        canvas.draw.line([canvas.px(x, z) for x, z in path], fill=(230, 120, 0), width=3)
    if target:
        _mark_targets(canvas, scene, target, success_distance)
    _number_goals(canvas, steps)
    start = start or scene.agent_start
    canvas.dot(start.x, start.z, 7, fill=(30, 90, 220))
    tip = (start.x + 0.3 * np.sin(np.radians(start.yaw)), start.z + 0.3 * np.cos(np.radians(start.yaw)))
    canvas.draw.line([canvas.px(start.x, start.z), canvas.px(*tip)], fill=(30, 90, 220), width=3)
    canvas.label(start.x + 0.1, start.z - 0.1, "start", fill=(30, 90, 220))
    return canvas.image


def _mark_targets(canvas: _MapCanvas, scene: Scene, target: str, success_distance: float) -> None:
    """Each instance of the target: a cross at its box centre (where success is measured) and the success ring."""
    instances = scene.objects_of_type(target)
    radius = success_distance * canvas.scale
    for obj in instances:
        u, v = canvas.px(obj.aabb_center[0], obj.aabb_center[2])
        canvas.draw.ellipse([u - radius, v - radius, u + radius, v + radius], outline=(235, 150, 150), width=1)
        canvas.draw.line([u - 7, v - 7, u + 7, v + 7], fill=TARGET_COLOUR, width=3)
        canvas.draw.line([u - 7, v + 7, u + 7, v - 7], fill=TARGET_COLOUR, width=3)
    note = (f"x = {target} ({len(instances)} instance{'s' if len(instances) != 1 else ''}): evaluator's view, "
            f"not the agent's; ring = {success_distance:g} m success distance")
    canvas.draw.text((MARGIN, 4), note, fill=TARGET_COLOUR)


def _number_goals(canvas: _MapCanvas, steps: Sequence[Mapping[str, Any]]) -> None:
    """Each movement's goal point with its step number; the goals' names listed along the bottom."""
    names = []
    for step in steps:
        number = int(step["step"])
        x, z = step["target_point"]
        u, v = canvas.px(x, z)
        canvas.draw.ellipse([u - 8, v - 8, u + 8, v + 8], fill=(255, 255, 255), outline=GOAL_COLOUR, width=2)
        canvas.draw.text((u - 3 if number < 10 else u - 6, v - 6), str(number), fill=GOAL_COLOUR)
        goal = step.get("goal") or {}
        label = goal.get("name") or step.get("kind", "")
        names.append(f"{number}: {label}" + (f" ({goal['id']})" if goal.get("id") else "")
                     + (" - found" if step.get("success") else ""))
    if names:
        canvas.draw.text((MARGIN, canvas.image.height - 14), "goals: " + "; ".join(names)[:160], fill=GOAL_COLOUR)


def graph_picture(graph: HierarchicalSceneGraph, title: str = "") -> Image.Image:
    """The hierarchical scene graph as a tree: room -> workspaces -> objects."""
    workspaces = list(graph.workspaces.values())
    columns = max(1, len(workspaces))
    width = max(400, 150 * columns)
    rows = max([len(w.object_ids) for w in workspaces] + [0])
    height = 150 + 24 * rows + 40
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    root = (width // 2, 20)
    draw.rectangle([root[0] - 40, 10, root[0] + 40, 34], outline=(60, 60, 60), fill=(235, 235, 235))
    draw.text((root[0] - 30, 16), graph.room, fill=(0, 0, 0))
    if title:
        draw.text((8, 4), title, fill=(90, 90, 90))
    for i, ws in enumerate(workspaces):
        cx = int((i + 0.5) * width / columns)
        draw.line([root[0], 34, cx, 80], fill=(150, 150, 150))
        draw.rectangle([cx - 70, 80, cx + 70, 104], outline=(0, 120, 0), fill=(225, 245, 225))
        draw.text((cx - 64, 86), ws.key[:22], fill=(0, 80, 0))
        for k, obj in enumerate(graph.objects_in(ws.id)):
            y = 120 + 24 * k
            draw.line([cx, 104, cx - 60, y + 8], fill=(200, 200, 200))
            draw.text((cx - 60, y), obj.key[:24], fill=(40, 40, 140))
    orphans = [o for o in graph.objects.values() if o.workspace_id is None]
    if orphans:
        draw.text((8, height - 20), "no workspace: " + ", ".join(o.key for o in orphans)[:200], fill=(120, 120, 120))
    return image


def depth_image(depth: np.ndarray) -> Image.Image:
    """Depth as 16-bit PNG in millimetres (lossless, what robot tools read)."""
    millimetres = np.clip(np.nan_to_num(depth) * 1000.0, 0, 65535).astype(np.uint16)
    return Image.fromarray(millimetres)


def instance_image(instance: np.ndarray) -> Image.Image:
    """Instance indices as a 16-bit PNG (index + 1; 0 = room shell)."""
    return Image.fromarray((instance.astype(np.int32) + 1).clip(0, 65535).astype(np.uint16))
