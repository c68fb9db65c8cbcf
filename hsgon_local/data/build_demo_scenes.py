"""Builds ``demo_scenes.json``: two small rooms of our own, the package's embedded default.

Run ``python -m hsgon_local.data.build_demo_scenes`` to regenerate the file (deterministic).
The rooms are authored here, box by box, in the documented ``ithor_offline_scenes/v1`` format;
nothing comes from AI2-THOR's assets.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hsgon_local.types.files import write_atomic

GRID = 0.25
AGENT_Y = 0.9
AGENT_RADIUS = 0.2

# (type, centre xyz, size xyz, parent type or None, flags)
Item = tuple[str, tuple[float, float, float], tuple[float, float, float], str | None, str]

KITCHEN: list[Item] = [
    ("CounterTop", (0.0, 0.45, 1.6), (3.6, 0.9, 0.7), None, "receptacle"),
    ("Sink", (0.9, 0.86, 1.6), (0.6, 0.08, 0.5), "CounterTop", "receptacle"),
    ("StoveBurner", (-0.3, 0.91, 1.6), (0.3, 0.02, 0.3), "CounterTop", "receptacle"),
    ("Fridge", (1.55, 0.9, -1.5), (0.75, 1.8, 0.75), None, "receptacle openable moveable"),
    ("DiningTable", (-0.6, 0.38, -0.7), (1.2, 0.76, 0.8), None, "receptacle moveable"),
    ("Chair", (-0.6, 0.45, -1.4), (0.45, 0.9, 0.45), None, "receptacle moveable"),
    ("Cabinet", (-1.2, 1.8, 1.75), (1.0, 0.6, 0.45), None, "receptacle openable"),
    ("GarbageCan", (1.75, 0.25, 0.3), (0.35, 0.5, 0.35), None, "receptacle moveable"),
    ("Bread", (-1.1, 0.96, 1.55), (0.3, 0.12, 0.15), "CounterTop", "pickupable"),
    ("Toaster", (-1.5, 1.0, 1.7), (0.25, 0.2, 0.18), "CounterTop", "receptacle moveable"),
    ("CoffeeMachine", (0.3, 1.05, 1.75), (0.25, 0.3, 0.25), "CounterTop", "receptacle moveable"),
    ("Mug", (0.3, 0.95, 1.5), (0.1, 0.1, 0.1), "CounterTop", "pickupable receptacle"),
    ("Pot", (-0.3, 1.0, 1.6), (0.25, 0.16, 0.25), "StoveBurner", "pickupable receptacle"),
    ("DishSponge", (0.9, 0.93, 1.6), (0.1, 0.05, 0.07), "Sink", "pickupable"),
    ("Egg", (1.55, 1.0, -1.5), (0.05, 0.06, 0.05), "Fridge", "pickupable"),
    ("Lettuce", (1.55, 0.5, -1.45), (0.2, 0.2, 0.2), "Fridge", "pickupable"),
    ("Plate", (-1.2, 1.7, 1.75), (0.25, 0.03, 0.25), "Cabinet", "pickupable receptacle"),
    ("Apple", (-0.3, 0.81, -0.6), (0.09, 0.1, 0.09), "DiningTable", "pickupable"),
    ("Bowl", (-0.9, 0.81, -0.8), (0.18, 0.08, 0.18), "DiningTable", "pickupable receptacle"),
    ("Fork", (-0.6, 0.77, -0.95), (0.03, 0.02, 0.2), "DiningTable", "pickupable"),
    ("SaltShaker", (-0.15, 0.81, -0.85), (0.05, 0.1, 0.05), "DiningTable", "pickupable"),
]

BEDROOM: list[Item] = [
    ("Bed", (0.9, 0.3, 1.4), (1.6, 0.6, 2.0), None, "receptacle"),
    ("Desk", (-1.45, 0.38, 0.2), (0.7, 0.76, 1.4), None, "receptacle moveable"),
    ("Chair", (-0.9, 0.45, 0.2), (0.45, 0.9, 0.45), None, "receptacle moveable"),
    ("Dresser", (1.3, 0.45, -2.1), (1.2, 0.9, 0.5), None, "receptacle moveable"),
    ("Drawer", (1.3, 0.6, -1.95), (1.0, 0.2, 0.4), "Dresser", "receptacle openable"),
    ("SideTable", (-0.1, 0.3, 2.2), (0.45, 0.6, 0.4), None, "receptacle moveable"),
    ("ShelvingUnit", (-1.6, 0.8, -1.8), (0.4, 1.6, 0.9), None, "receptacle moveable"),
    ("GarbageCan", (-0.3, 0.2, -2.2), (0.3, 0.4, 0.3), None, "receptacle moveable"),
    ("Pillow", (0.9, 0.66, 2.15), (0.6, 0.12, 0.35), "Bed", "pickupable"),
    ("Laptop", (0.6, 0.62, 1.0), (0.35, 0.03, 0.25), "Bed", "pickupable"),
    ("CellPhone", (1.3, 0.61, 0.8), (0.08, 0.02, 0.15), "Bed", "pickupable"),
    ("DeskLamp", (-1.55, 0.96, -0.3), (0.2, 0.4, 0.2), "Desk", "moveable"),
    ("Book", (-1.45, 0.78, 0.3), (0.2, 0.04, 0.28), "Desk", "pickupable"),
    ("Pencil", (-1.3, 0.77, 0.6), (0.02, 0.02, 0.16), "Desk", "pickupable"),
    ("AlarmClock", (-0.1, 0.66, 2.2), (0.14, 0.12, 0.08), "SideTable", "pickupable"),
    ("KeyChain", (1.3, 0.62, -1.95), (0.06, 0.02, 0.06), "Drawer", "pickupable"),
    ("CD", (1.6, 0.91, -2.1), (0.12, 0.01, 0.12), "Dresser", "pickupable"),
    ("Vase", (-1.6, 1.1, -1.8), (0.12, 0.25, 0.12), "ShelvingUnit", "pickupable"),
    ("TeddyBear", (-1.6, 0.5, -1.6), (0.25, 0.3, 0.2), "ShelvingUnit", "pickupable"),
]

ROOMS = {
    "DemoKitchen": ("Kitchen", KITCHEN, (-2.0, 2.0), (-2.0, 2.0), (-1.5, -1.75, 0.0)),
    "DemoBedroom": ("Bedroom", BEDROOM, (-2.0, 2.0), (-2.5, 3.0), (-0.25, -1.5, 0.0)),
}


def _object_id(kind: str, centre: tuple[float, float, float]) -> str:
    return f"{kind}|{centre[0]:+06.2f}|{centre[1]:+06.2f}|{centre[2]:+06.2f}"


def _objects(items: list[Item]) -> list[dict[str, Any]]:
    ids = {kind: _object_id(kind, centre) for kind, centre, _, _, _ in items}
    objects = []
    for kind, centre, size, parent, flags in items:
        objects.append({
            "id": ids[kind],
            "type": kind,
            "position": dict(zip("xyz", (centre[0], centre[1] - size[1] / 2, centre[2]), strict=True)),
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "aabb": {"center": dict(zip("xyz", centre, strict=True)), "size": dict(zip("xyz", size, strict=True))},
            "oobb": None,
            "parent_receptacles": [ids[parent]] if parent else [],
            "receptacle": "receptacle" in flags,
            "pickupable": "pickupable" in flags,
            "moveable": "moveable" in flags,
            "openable": "openable" in flags,
            "is_open": False,
        })
    return objects


def _reachable(items: list[Item], xs: tuple[float, float], zs: tuple[float, float]) -> list[list[float]]:
    """Grid points inside the walls, clear of every floor-standing box by the agent radius."""
    footprints = [(c, s) for kind, c, s, parent, _ in items if parent is None and c[1] - s[1] / 2 < 0.5]
    points = []
    nx, nz = round((xs[1] - xs[0]) / GRID), round((zs[1] - zs[0]) / GRID)
    for i in range(1, nx):
        for j in range(1, nz):
            x, z = xs[0] + i * GRID, zs[0] + j * GRID
            if min(x - xs[0], xs[1] - x, z - zs[0], zs[1] - z) < AGENT_RADIUS + 0.05:
                continue
            if any(abs(x - c[0]) < s[0] / 2 + AGENT_RADIUS and abs(z - c[2]) < s[2] / 2 + AGENT_RADIUS
                   for c, s in footprints):
                continue
            points.append([round(x, 2), round(z, 2)])
    return points


def build() -> dict[str, Any]:
    scenes = []
    for name, (room_type, items, xs, zs, (sx, sz, yaw)) in ROOMS.items():
        scenes.append({
            "scene": name,
            "room_type": room_type,
            "scene_bounds": {"min": [xs[0], 0.0, zs[0]], "max": [xs[1], 2.6, zs[1]]},
            "agent_start": {"position": {"x": sx, "y": AGENT_Y, "z": sz}, "rotation_y": yaw, "horizon": 0.0},
            "grid_size": GRID,
            "objects": _objects(items),
            "reachable_positions": _reachable(items, xs, zs),
        })
    return {
        "format": "ithor_offline_scenes/v1",
        "description": "hsgon-local's own demo rooms (authored box by box in build_demo_scenes.py).",
        "scenes": scenes,
    }


def main() -> None:
    path = Path(__file__).with_name("demo_scenes.json")
    write_atomic(path, json.dumps(build(), indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
