"""The depth-plane segmenter: a built frame with a table top, clutter on it, the floor and a wall
inside the table's (loose) detection box; the mask keeps the top's pixels and nothing else. With a
surface source (the support namer) it also segments the surfaces fitted under boxed objects, which a
COCO detector never boxes, and the local scene graph links the objects to them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hsgon_local.adapters.depth.depth_plane import DepthPlaneSegmenter, SegmenterInputError
from hsgon_local.adapters.depth.support import FrameError, SupportWorkspaceNamer

from hsgon_local.graph.local_graph import build_local_graph
from hsgon_local.types import Detection, Intrinsics, Observation
from hsgon_local.types.geometry import backproject, box_mask
from hsgon_local.types.interfaces import Segmenter
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import parse_scene

TOP = 0.75
INTRINSICS = Intrinsics(224, 224, 90.0)


def box_object(object_id: str, centre, size, parents=()):
    pickupable = object_id.startswith(("Mug", "Book"))
    return {
        "id": object_id, "type": object_id.split("|")[0], "position": list(centre),
        "aabb": {"center": list(centre), "size": list(size)}, "parent_receptacles": list(parents),
        "pickupable": pickupable, "receptacle": not pickupable,
    }


@pytest.fixture(scope="module")
def table_frame() -> tuple[Observation, np.ndarray, dict[str, np.ndarray]]:
    """The frame, the table's instance mask and the clutter's: a mug and a book on a 0.75 m table by a wall."""
    objects = [
        box_object("Floor|0", (0.0, -0.05, 0.0), (6.0, 0.1, 6.0)),
        box_object("DiningTable|1", (0.0, TOP / 2, 1.5), (1.2, TOP, 0.8), ["Floor|0"]),
        box_object("Mug|2", (0.2, TOP + 0.05, 1.4), (0.1, 0.1, 0.1), ["DiningTable|1"]),
        box_object("Book|3", (-0.3, TOP + 0.02, 1.6), (0.25, 0.04, 0.3), ["DiningTable|1"]),
    ]
    scene = parse_scene(
        {
            "scene": "Built", "room_type": "Kitchen",
            "scene_bounds": {"min": [-3, -0.1, -3], "max": [3, 2.6, 2.2]},  # a wall 0.3 m behind the table
            "agent_start": {"position": [0.0, 0.9, 0.0], "rotation_y": 0.0, "horizon": 30.0},
            "reachable_positions": [[x * 0.25, z * 0.25] for x in range(-4, 5) for z in range(-4, 1)],
            "objects": objects,
        },
        "built",
        0,
    )
    frame = Renderer(scene, INTRINSICS).render(scene.agent_start)
    observation = Observation(frame.rgb, frame.depth, scene.agent_start, INTRINSICS)
    clutter = {"mug": frame.instance == 2, "book": frame.instance == 3, "shell": frame.instance == -1}
    return observation, frame.instance == 1, clutter


def loose_box(mask: np.ndarray, pad: int = 20) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (max(0, cols[0] - pad), max(0, rows[0] - pad), min(224, cols[-1] + 1 + pad), min(224, rows[-1] + 1 + pad))


def test_is_a_segmenter() -> None:
    assert isinstance(DepthPlaneSegmenter(), Segmenter) and DepthPlaneSegmenter().name == "depth-plane"


def test_the_mask_keeps_the_table_top_and_drops_floor_wall_and_clutter(table_frame) -> None:
    observation, table, clutter = table_frame
    box = loose_box(table)
    inside = box_mask(table.shape, box)
    assert (clutter["shell"] & inside).sum() > 500 and (clutter["mug"] & inside).any() and (clutter["book"] & inside).any()
    segmenter = DepthPlaneSegmenter()
    segmenter.use_detections([Detection("dining table", box, 0.8), Detection("cup", (0, 0, 10, 10), 0.9)])
    (segment,) = segmenter.segment(observation, ["dining table"])
    assert (segment.name, segment.score) == ("dining table", 0.8)
    mask = segment.mask
    assert not (mask & ~inside).any()
    heights = backproject(observation.depth, observation.pose, INTRINSICS, mask)[:, 1]
    assert np.abs(heights - TOP).max() <= 0.03
    # the table's top face: its pixels at the top's height (its front face is below)
    table_heights = np.full(table.shape, np.nan)
    table_heights[table] = backproject(observation.depth, observation.pose, INTRINSICS, table)[:, 1]
    top_face = table & (np.abs(np.nan_to_num(table_heights, nan=-9.0) - TOP) <= 0.01)
    assert top_face.sum() > 300
    # every pixel of the top face but its one-pixel rim, where no normal can be measured across the edge
    inner = top_face.copy()
    inner[1:] &= top_face[:-1]
    inner[:-1] &= top_face[1:]
    inner[:, 1:] &= top_face[:, :-1]
    inner[:, :-1] &= top_face[:, 1:]
    inner[[0, -1]] = False
    inner[:, [0, -1]] = False
    assert (mask & inner).sum() >= 0.98 * inner.sum()
    assert (mask & top_face).sum() >= 0.85 * top_face.sum()
    assert not (mask & (clutter["mug"] | clutter["shell"])).any()
    assert (mask & clutter["book"]).sum() <= 0.05 * clutter["book"].sum()  # a 4 cm book sits in the tolerance band's edge
    x1, y1, x2, y2 = segment.box
    assert mask[y1:y2, x1:x2].sum() == mask.sum()


def test_handed_detections_serve_one_frame_then_the_detector_is_asked(table_frame) -> None:
    observation, table, _ = table_frame

    class OneBoxDetector:
        name = "fixed"
        calls = 0

        def detect(self, observation: Observation) -> list[Detection]:
            OneBoxDetector.calls += 1
            return [Detection("refrigerator", loose_box(table), 0.7)]

    segmenter = DepthPlaneSegmenter(detector=OneBoxDetector())
    segmenter.use_detections([Detection("dining table", loose_box(table))])
    assert [s.name for s in segmenter.segment(observation, ["dining table"])] == ["dining table"]
    assert OneBoxDetector.calls == 0
    # the oracle's spelling of a COCO label finds the detector's box
    assert [s.name for s in segmenter.segment(observation, ["fridge"])] == ["fridge"]
    assert OneBoxDetector.calls == 1
    assert segmenter.segment(observation, ["bed"]) == []


def test_no_boxes_at_all_is_refused(table_frame) -> None:
    with pytest.raises(SegmenterInputError, match="use_detections"):
        DepthPlaneSegmenter().segment(table_frame[0], ["dining table"])


def test_a_box_with_no_depth_gives_no_segment(table_frame) -> None:
    observation, table, _ = table_frame
    segmenter = DepthPlaneSegmenter()
    segmenter.use_detections([Detection("dining table", loose_box(table))])
    assert segmenter.segment(replace(observation, depth=np.zeros_like(observation.depth)), ["dining table"]) == []


def test_bad_depth_and_options_are_refused(table_frame) -> None:
    observation, table, _ = table_frame
    segmenter = DepthPlaneSegmenter()
    segmenter.use_detections([Detection("dining table", loose_box(table))])
    with pytest.raises(FrameError, match="depth"):
        segmenter.segment(replace(observation, depth=observation.depth[:, :50]), ["dining table"])
    with pytest.raises(SegmenterInputError, match="bin_size"):
        DepthPlaneSegmenter(bin_size=0.0)


# ---------------------------------------------------------------- fitted surfaces (no furniture box)


def cups(clutter: dict[str, np.ndarray]) -> list[Detection]:
    """What a COCO detector boxes here without the table: the mug (as a cup) and the book (as a bottle: no room cue)."""
    return [Detection("cup", loose_box(clutter["mug"], 2), 0.9), Detection("bottle", loose_box(clutter["book"], 2), 0.5)]


def test_a_fitted_surface_under_boxed_objects_is_a_segment(table_frame) -> None:
    observation, table, clutter = table_frame
    namer = SupportWorkspaceNamer()
    detections = cups(clutter)
    names = namer.infer(observation, detections)
    assert set(names.values()) == {"table"}  # 0.75 m, no room cue: the namer's rule
    segmenter = DepthPlaneSegmenter(surfaces=namer)
    segmenter.use_detections(detections)
    (segment,) = segmenter.segment(observation, sorted(set(names.values())))
    assert (segment.name, segment.score) == ("table", 0.9)  # one table for both, the best detection's score
    heights = backproject(observation.depth, observation.pose, INTRINSICS, segment.mask)[:, 1]
    assert np.abs(heights - TOP).max() <= 0.03
    assert (segment.mask & table).sum() >= 0.99 * segment.mask.sum()
    assert not (segment.mask & (clutter["mug"] | clutter["shell"])).any()
    x1, y1, x2, y2 = segment.box
    assert mask_box_holds(segment.mask, (x1, y1, x2, y2))
    graph = build_local_graph(observation, detections, names, [segment])
    assert [w.name for w in graph.workspaces] == ["table"]
    assert graph.edges == {0: 0, 1: 0}  # both objects on the table workspace


def mask_box_holds(mask: np.ndarray, box: tuple[int, int, int, int]) -> bool:
    x1, y1, x2, y2 = box
    return bool(mask[y1:y2, x1:x2].sum() == mask.sum() and mask[y1].any() and mask[y2 - 1].any())


def test_fitted_surfaces_of_names_not_asked_for_are_not_segmented(table_frame) -> None:
    observation, _, clutter = table_frame
    segmenter = DepthPlaneSegmenter(surfaces=SupportWorkspaceNamer())
    segmenter.use_detections(cups(clutter))
    assert segmenter.segment(observation, ["countertop", "shelf"]) == []
    segmenter.use_detections(cups(clutter))
    assert segmenter.segment(observation, []) == []


def test_without_a_surface_source_only_boxes_are_refined(table_frame) -> None:
    observation, _, clutter = table_frame
    segmenter = DepthPlaneSegmenter()
    segmenter.use_detections(cups(clutter))
    assert segmenter.segment(observation, ["table"]) == []


def test_the_source_measures_the_frame_when_the_namer_did_not(table_frame) -> None:
    """A segmenter with its own namer (how its config builds it) gives what a shared one gives."""
    observation, _, clutter = table_frame
    detections = cups(clutter)
    shared = SupportWorkspaceNamer()
    shared.infer(observation, detections)
    answers = []
    for source in (shared, SupportWorkspaceNamer()):
        segmenter = DepthPlaneSegmenter(surfaces=source)
        segmenter.use_detections(detections)
        answers.append(segmenter.segment(observation, ["table"]))
    (a,), (b,) = answers
    assert (a.name, a.box, a.score) == (b.name, b.box, b.score) and (a.mask == b.mask).all()


def test_a_surface_smaller_than_min_pixels_is_dropped(table_frame) -> None:
    observation, _, clutter = table_frame
    segmenter = DepthPlaneSegmenter(surfaces=SupportWorkspaceNamer(), min_pixels=224 * 224)
    segmenter.use_detections(cups(clutter))
    assert segmenter.segment(observation, ["table"]) == []
