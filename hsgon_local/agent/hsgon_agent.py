"""The HSG-ON agent: observations in, actions out (habitat-style ``reset`` / ``act``).

Each call to ``act`` folds the observation into the global hierarchical scene graph; while a
360° scan is under way the answer is the next rotation, after it a ``NavigateTo`` the
workspace the ranker likes best (or, with none left, towards the least-observed reachable
area). The agent sees only what a robot would: frames, its pose, and the free-space map it
plans on. It never reads the observation's ground-truth channel; its perception adapters
may (the oracle ones do, as stand-ins for real models).

The room layer (``build_rooms``, before every decision) comes from what the agent has observed, never
from scene labels. It plans on the full reachable grid, but its rooms come only from:

1. **observed floor**: a reachable grid point is observed when (a) it lies within the setting's depth
   range (10 m unconstrained, 1.2 m constrained; unlimited without a setting) of a scan position *and*
   in line of sight of it on the free grid: the straight segment from the grid point nearest the scan
   position to it, sampled every ``SIGHT_STEP`` (half a grid cell), stays on reachable cells; or (b) a
   depth ray of one of its frames passes over its cell or ends in it: every ``RAY_STRIDE``-th pixel row
   and column with a valid depth within the range, from the camera to the point it hit, seen from above
   and sampled every half cell (pixels with no reading or beyond the range say nothing). Walls leave no
   reachable cells and stop rays, so a room behind a wall is unobserved until the agent sees into it
   through a doorway (the VLFM-style baseline's ``frontier.observed_mask`` uses the range alone; with a
   10 m range that would observe the whole house from the start);
2. **rooms**: the observed points segmented by ``rooms.segment_rooms`` (its rules 1-6: doorways are
   one-point-wide passages at least 0.5 m deep; small or strip-like parts join a neighbour); a segment
   still under ``rooms.MIN_ROOM_AREA`` (1.5 m^2: an island of floor seen through a doorway, touching no
   other part) is not a room yet and its points are left out (the largest segment stays when all are
   that small). Rooms are numbered in the segmentation's order. A room nobody has observed has no node;
3. **workspaces**: each workspace goes to the room of the observed grid point nearest (straight line, x-z)
   its position; ties go to the first point in (x, z) order. So every workspace is in exactly one room;
4. **names**: each room is named by the agent's room namer from the names of its workspaces, their objects and
   the objects standing in it on no workspace (a bed, a toilet, a fridge: each in the room of the observed point
   nearest it, as a workspace; they name a room better than anything else and are in no room's ``workspace_ids``)
   (``ranking.rankers.TextRoomNamer``: the text encoder against ``ranking.rankers.ROOM_NAMES``); a room with
   nothing in it, the only room, or an agent without a namer gives ``"room"``. Room ids are renumbered at
   every build.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hsgon_local.agent.navigator import AgentMap, Navigator, beyond
from hsgon_local.agent.perception_cache import (
    CachedFrame,
    Counters,
    PerceptionCache,
    ScanState,
    chain_start,
    frame_key,
)
from hsgon_local.graph.local_graph import LocalSceneGraph, build_local_graph, detection_clouds, local_objects
from hsgon_local.graph.nodes import RoomNode
from hsgon_local.graph.points import PointCloud
from hsgon_local.graph.scene_graph import Association, HierarchicalSceneGraph, MergeReport
from hsgon_local.mapping.free_space import (  # noqa: F401 - FloorLookup, sight_mask, ray_mask: re-exported
    RAY_STRIDE,
    SIGHT_STEP,
    FloorLookup,
    FreeSpaceMap,
    ray_mask,
    sight_mask,
)
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.mapping.occupancy import DEFAULT_CAMERA_HEIGHT, ObservedMap
from hsgon_local.mapping.rooms import MIN_ROOM_AREA, segment_rooms
from hsgon_local.perception.pipeline import Perception, PerceptionPipeline
from hsgon_local.ranking.rankers import UNNAMED_ROOM, RoomNamer
from hsgon_local.types import Action, AgentSummary, Detection, NavigateTo, Observation, Rotate
from hsgon_local.types.interfaces import (
    ExplorationAware,
    PoseAware,
    Ranker,
    Resettable,
    usage_of,
)
from hsgon_local.types.protocol import Setting
from hsgon_local.types.timing import Timer, query_counts, totals_dict


@dataclass(frozen=True)
class AgentConfig:
    scan_step_deg: float = 30.0  # the 360° scan's yaw increment (the paper's value was lost)
    arrive_tolerance: float = 0.3  # metres: closer than this to the approach point counts as arrived

    def __post_init__(self) -> None:
        if self.scan_step_deg <= 0 or 360.0 % self.scan_step_deg > 1e-9:
            raise ValueError(f"scan_step_deg must divide 360, got {self.scan_step_deg}")

    @property
    def scan_views(self) -> int:
        return round(360.0 / self.scan_step_deg)


class HSGONAgent:
    def __init__(
        self,
        perception: Perception,
        ranker: Ranker,
        config: AgentConfig | None = None,
        timer: Timer | None = None,
        cache: PerceptionCache | None = None,
        room_namer: RoomNamer | None = None,
    ) -> None:
        self.perception, self.ranker = perception, ranker
        self.config = config or AgentConfig()
        self.timer = timer or Timer()
        self.cache = cache
        self.target = ""
        self.depth_range: float | None = None
        # Optional capabilities, checked once: per-episode state, pose-aware rankers, a keyed LVLM cache.
        self._resettable = [a for a in (ranker, perception.detector, perception.lvlm, perception.segmenter)
                            if isinstance(a, Resettable)]
        self._pose_aware = ranker if isinstance(ranker, PoseAware) else None
        self._exploration_aware = ranker if isinstance(ranker, ExplorationAware) else None
        self.pipeline = PerceptionPipeline(perception, self.timer)  # detect -> name -> segment, as `hsgon perceive`
        self._room_namer = room_namer  # the room layer's: the ranker is asked to rank, once per decision, nothing else
        # Whole scans are shared only where perception keeps no state of its own (a keyed LVLM remembers instances).
        self._may_share_scans = cache is not None and cache.share_scans and self.pipeline.keyed is None

    def reset(self, target: str, grid: ReachableGrid | None, setting: Setting | None = None, seed: int = 0,
              grid_size: float = 0.25, camera_height: float = DEFAULT_CAMERA_HEIGHT) -> None:
        """A new episode: the target's name, the free-space map, the setting (its depth range) and a seed.

        ``grid`` is the given map (``map = "given"``); None builds the agent's own from depth alone
        (``map = "observed"``: an occupancy grid on ``grid_size`` cells, the floor ``camera_height`` below the
        camera)."""
        if not target.strip():
            raise ValueError("the target name is empty")
        self.timer.reset()
        self.target = target
        self.depth_range = setting.depth_range if setting is not None else None
        # The grid and what was observed of it: the map is the only owner, nothing assigns the grid.
        self.map: AgentMap = (FreeSpaceMap(grid, self.depth_range) if grid is not None
                              else ObservedMap(grid_size, self.depth_range, camera_height))
        step = setting.max_step_metres if setting is not None else None
        rule = setting.constrained_rule if setting is not None else "path"
        self.navigator = Navigator(self.map, self.config.arrive_tolerance, step, rule)
        self._report_blocked = False
        self.graph = HierarchicalSceneGraph()
        # Scan sharing (perception_cache) on a given map, whose state then follows from the frames alone.
        self._shares_scans = self._may_share_scans and isinstance(self.map, FreeSpaceMap)
        self._chain = chain_start(grid, self.depth_range) if self._shares_scans else ()
        self._chain_grid = grid
        self._chain_counters: list[Counters] = []  # each frame's perception counters since reset, in order
        self._deferred: list[Observation] = []  # frames put off while another job's scan is expected to match
        self.visited: set[str] = set()
        self.scan_positions: list[tuple[float, float]] = []
        self._segments: tuple[int, ObservedSegments] | None = None  # (map version, its segmentation)
        self._views_left = self.config.scan_views
        self._goal: NavigateTo | None = None
        for adapter in self._resettable:
            adapter.reset(seed)

    @property
    def grid(self) -> ReachableGrid:
        """The grid the agent plans on (its map's; change it through ``self.map``)."""
        return self.map.grid

    @property
    def map_mode(self) -> str:
        return "observed" if isinstance(self.map, ObservedMap) else "given"

    def update_free_space(self, points: np.ndarray, grid_size: float | None = None) -> None:
        """A new free-space map (grown, shrunk or replaced): later decisions plan on it; what was observed of
        the old one stays observed where the new one has the same cell. An agent that built its own map from
        depth plans on the given one from now on (its blocked goals stay blocked)."""
        if isinstance(self.map, ObservedMap):
            self.map = FreeSpaceMap(ReachableGrid(np.asarray(points, dtype=float), grid_size or self.map.grid_size),
                                    self.depth_range)
            self.navigator.map = self.map
            return
        self.map.replace(points, grid_size)

    def report_blocked(self) -> None:
        """The last ``NavigateTo`` could not be finished (the robot stopped short): the next ``act`` marks the first
        cell of the way it did not enter as occupied and chooses again at once, never the same goal."""
        if self._goal is None:
            raise ValueError("no move to report as blocked: report_blocked() follows a navigate-to answer")
        self._report_blocked = True

    def act(self, observation: Observation) -> Action:
        rechoose = False
        if self._goal is not None:
            rechoose = self._arrive(observation)
        self.integrate(observation)
        self._views_left -= 1
        if self._views_left > 0 and not rechoose:
            return Rotate(self.config.scan_step_deg)
        self._views_left = self.config.scan_views  # the next act() after a move starts a new scan
        self._goal = self.decide(observation)
        return self._goal

    def summary(self) -> AgentSummary:
        """The episode so far: the ranker's name, the graph's paper dictionary, stage timings and query counts."""
        timing = totals_dict(self.timer)
        return AgentSummary(self.ranker.name, self.graph.to_paper_dict(), query_counts(timing), timing)

    def _arrive(self, observation: Observation) -> bool:
        """The last move is over; whether it was reported blocked (then the agent chooses again at once)."""
        goal = self._goal
        assert goal is not None
        self._goal = None
        here = observation.pose.xz
        reported, self._report_blocked = self._report_blocked, False
        if reported or (goal.path is not None and math.dist(here, self.navigator.expected_stop(goal.path)) > 1e-6):
            self.navigator.note_blocked(goal.point, goal.path, here)  # the environment refused a step of it
            return reported
        reached = math.dist(here, goal.point) <= self.config.arrive_tolerance
        if reached and goal.node_id is not None:
            self.visited.add(goal.node_id)
        return False

    # -------------------------------------------------------------- perception

    @property
    def graph(self) -> HierarchicalSceneGraph:
        """The global graph (frames put off by scan sharing are integrated first: whoever reads it sees them)."""
        if self._deferred:
            self._catch_up()
        return self._graph

    @graph.setter
    def graph(self, graph: HierarchicalSceneGraph) -> None:
        self._graph = graph

    def integrate(self, observation: Observation) -> None:
        """One frame into the global graph (detect, name workspaces, segment, build, merge)."""
        key = None
        if self._shares_scans:
            self._stop_sharing_if_the_map_changed()
        if self._shares_scans:
            key = frame_key(observation, self.depth_range)
            self._chain += (key,)
            assert self.cache is not None
            if self.cache.saw(self._chain):  # another job integrated these very frames: restore its state later
                self._deferred.append(observation)
                return
            self._catch_up()
        counters = self._integrate_now(observation, key)
        if self._shares_scans:
            self._chain_counters.append(counters)

    def _integrate_now(self, observation: Observation, key: tuple | None = None) -> Counters:
        """``integrate`` without scan sharing; returns the frame's perception counters."""
        pose = observation.pose
        if not self.scan_positions or self.scan_positions[-1] != pose.xz:
            self.scan_positions.append(pose.xz)
        with self.timer.span("rooms", "segment"):
            self.map.look_from(pose.xz)
            self.map.mark_rays(observation)
        association = None
        if self.cache is None:
            local, association, counters = self._perceive(observation)
        else:
            key = key or frame_key(observation, self.depth_range)
            cached = self.cache.frames.get(key)
            if cached is not None:
                self.cache.hits += 1
                self.pipeline.replay(cached.counters)
                local, counters = cached.local, cached.counters
            else:
                local, association, counters = self._perceive(observation)
                self.cache.frames[key] = CachedFrame(local, counters)
        with self.timer.span("graph", "hsg"):
            report = self._graph.merge(local, association)
        self._remember_new_instances(local, report)
        return counters

    # -------------------------------------------------------------- scan sharing (agent.perception_cache)

    # All that integrating frames changes; each value's copy() is independent where it matters (the graph copies its
    # nodes, the map its observed floor; the lists hold values that are replaced, never changed in place).
    _SCAN_STATE = ("_graph", "scan_positions", "map")

    def _scan_state(self) -> dict[str, Any]:
        return {name: getattr(self, name).copy() for name in self._SCAN_STATE}

    def _stop_sharing_if_the_map_changed(self) -> None:
        """A map changed by something other than frames (a blocked cell, a new free-space map) leaves the frames
        short of a key: this episode shares no more scans."""
        assert isinstance(self.map, FreeSpaceMap)
        if self.map.blocked or self.map.grid is not self._chain_grid:
            self._catch_up()
            self._shares_scans = False

    def _catch_up(self) -> None:
        """Integrate the frames put off: no job's state can stand in for them after all."""
        frames, self._deferred = self._deferred, []
        for observation in frames:
            self._chain_counters.append(self._integrate_now(observation))

    def _settle_scan(self) -> None:
        """At a decision: restore the state another job reached after these frames, or keep this one for others."""
        if self._shares_scans:
            self._stop_sharing_if_the_map_changed()
        if not self._shares_scans:
            return
        assert self.cache is not None
        state = self.cache.scans.get(self._chain) if self._deferred else None
        if state is None:
            self._catch_up()
            if self._chain not in self.cache.scans:
                with self.timer.span("graph", "hsg"):
                    self.cache.store_scan(self._chain, ScanState(self._scan_state(), tuple(self._chain_counters)))
            return
        with self.timer.span("graph", "hsg"):
            for name, value in state.fields.items():
                setattr(self, name, value.copy())
        self.navigator.map = self.map
        self._segments = None  # the restored map's segmentation is computed for it
        for counters in state.counters[len(self._chain_counters):]:  # the frames put off, as they counted
            self.pipeline.replay(counters)
        self._chain_counters = list(state.counters)
        self._deferred = []
        self.cache.scan_hits += 1

    def _remember_new_instances(self, local: LocalSceneGraph, report: MergeReport) -> None:
        """Tell a caching LVLM which graph object each freshly named detection became, so the next
        sighting of that instance (keyed by its id) costs no query."""
        keyed = self.pipeline.keyed
        if keyed is None:
            return
        for obj, object_id in zip(local.objects, report.object_ids, strict=True):
            if obj.workspace_name:
                keyed.remember(object_id, obj.workspace_name)

    def _perceive(self, observation: Observation) -> tuple[LocalSceneGraph, Association | None, Counters]:
        """The frame's local graph; for a keyed LVLM also its objects' association with the graph, made once,
        before naming (its node ids are the LVLM's keys) and handed on to the merge."""
        associated: list[tuple[list[PointCloud | None], Association]] = []

        def instance_keys(frame: Observation, detections: Sequence[Detection]) -> list[str | None]:
            clouds = detection_clouds(frame, detections, self.depth_range)
            association = self._graph.associate(local_objects(detections, clouds))
            associated.append((clouds, association))
            ids = iter(association.report.object_ids)
            return [next(ids) if cloud is not None else None for cloud in clouds]

        frame = self.pipeline.perceive(observation, self.depth_range, instance_keys)
        clouds, association = associated[0] if associated else (None, None)
        with self.timer.span("graph", "hsg"):
            local = build_local_graph(frame.observation, frame.detections, frame.names, frame.segments, self.depth_range,
                                      object_clouds=clouds, embeddings=frame.embeddings)
        return local, association, frame.counters

    # -------------------------------------------------------------- decisions

    def decide(self, observation: Observation) -> NavigateTo:
        """The next place to go: the best unvisited candidate, else an exploration move."""
        self._settle_scan()
        if self._pose_aware is not None:
            self._pose_aware.set_pose(observation.pose)
        if self._exploration_aware is not None:
            self._exploration_aware.set_exploration(self.grid, tuple(self.scan_positions), self.depth_range,
                                                    self.map.frontier_mask())
        with self.timer.span("rooms", "segment"):
            self.graph.set_rooms(rooms_of(self.graph, self._observed_segments(), self._room_namer))
        with self.timer.span("rank", self.ranker.name) as span:
            ranking = self.ranker.rank(self.target, self.graph, self.visited)
            span.add(decisions=1, **usage_of(self.ranker))
        here = observation.pose.xz
        for best in ranking.candidates:
            if best.node_id in self.visited:
                continue  # a ranker that ignores `visited` must not send us back
            kind = _goal_kind(best.node_id)
            point = self.navigator.approach(best.position[0], best.position[2], here, exact=kind == "frontier")
            if point is None:
                continue  # no way there on the agent's own map (or only to a blocked goal)
            if math.dist(point, here) > self.config.arrive_tolerance:
                look_at = (best.position[0], best.position[2])
                if kind == "frontier":  # a frontier is a floor point: face onwards, into the unobserved side
                    look_at = beyond(here, point)
                return NavigateTo(point, look_at, kind, best.node_id, ranking, self.navigator.path(here, point))
            # Its approach point is where we stand and we have just scanned here: it is visited.
            self.visited.add(best.node_id)
        return self._explore(observation)

    def observed(self) -> np.ndarray:
        """Which reachable grid points the agent has observed (rule 1 of the module docstring), as a mask."""
        if self._deferred:
            self._catch_up()
        return self.map.observed.copy()

    def _observed_segments(self) -> ObservedSegments:
        """The observed floor's segmentation, computed again only when the map changed since the last one."""
        if self._segments is None or self._segments[0] != self.map.version:
            self._segments = (self.map.version, segment_observed(self.grid, self.map.observed))
        return self._segments[1]

    def _explore(self, observation: Observation) -> NavigateTo:
        """Given map: the grid point farthest from every scan position; observed map: a frontier
        (``agent/navigator.py``)."""
        here = observation.pose.xz
        point, look_at = self.navigator.explore(here, self.scan_positions)
        return NavigateTo(point, look_at, "explore", path=self.navigator.path(here, point))


def _goal_kind(node_id: str) -> str:
    if node_id.startswith("obj_"):
        return "object"
    return "frontier" if node_id.startswith("frontier_") else "workspace"


# ---------------------------------------------------------------- the room layer (module docstring, rules 1-4)


@dataclass(frozen=True)
class ObservedSegments:
    """Rule 2's result: the observed points kept in rooms, each one's room label, and the rooms' areas."""

    points: np.ndarray  # (N, 2) x, z
    labels: np.ndarray  # (N,) segment label of each point
    kept: tuple[int, ...]  # the labels that are rooms, in order
    areas: tuple[float, ...]  # square metres per segment label


def segment_observed(grid: ReachableGrid, observed: np.ndarray) -> ObservedSegments:
    """Rule 2: the observed grid points segmented into rooms (no observed point: no room)."""
    points = grid.points[observed]
    if len(points) == 0:
        return ObservedSegments(points, np.zeros(0, dtype=np.int64), (), ())
    segmentation = segment_rooms(points, grid.grid_size)
    kept = _rooms_kept(segmentation.areas)
    in_room = np.isin(segmentation.labels, kept)
    return ObservedSegments(points[in_room], segmentation.labels[in_room], tuple(kept), segmentation.areas)


def build_rooms(graph: HierarchicalSceneGraph, grid: ReachableGrid, observed: np.ndarray,
                namer: RoomNamer | None) -> list[RoomNode]:
    """Rules 2-4: the observed points segmented into rooms, each workspace in the room of the observed point
    nearest it, each room named from what it holds. No observed point, no room."""
    return rooms_of(graph, segment_observed(grid, observed), namer)


def rooms_of(graph: HierarchicalSceneGraph, segments: ObservedSegments, namer: RoomNamer | None) -> list[RoomNode]:
    """Rules 3-4 on a segmentation: each workspace in the room of the observed point nearest it, each room named
    from what it holds (its workspaces, their objects, and the objects on no workspace nearest it). One room takes
    every workspace without a search, and is not named."""
    points, labels = segments.points, segments.labels
    if not segments.kept:
        return []
    members: dict[int, list[str]] = {int(k): [] for k in segments.kept}
    if len(members) == 1:
        members[int(segments.kept[0])] = list(graph.workspaces)
        return [RoomNode("room_0", UNNAMED_ROOM, members[int(segments.kept[0])], segments.areas[segments.kept[0]])]

    def nearest_room(position: Sequence[float]) -> int:
        return int(labels[int(np.argmin(np.hypot(points[:, 0] - position[0], points[:, 1] - position[2])))])

    for ws in graph.workspaces.values():
        members[nearest_room(ws.position)].append(ws.id)
    standing: dict[int, list[str]] = {label: [] for label in members}
    for obj in graph.objects.values():
        if obj.workspace_id is None:
            standing[nearest_room(obj.position)].append(obj.name)
    rooms = []
    for number, (label, workspace_ids) in enumerate(members.items()):
        names = [graph.workspaces[i].name for i in workspace_ids]
        names += [o.name for i in workspace_ids for o in graph.objects_in(i)] + standing[label]
        name = namer.name_room(names) if namer is not None and names else UNNAMED_ROOM
        rooms.append(RoomNode(f"room_{number}", name, workspace_ids, segments.areas[label]))
    return rooms


def _rooms_kept(areas: tuple[float, ...]) -> list[int]:
    """Rule 2's last step: the segments of at least ``rooms.MIN_ROOM_AREA``, in order; only the largest (the
    first of the largest) when none is that big. ``segment_rooms`` merges a small part into a neighbour
    through a passage, but an island of observed floor (a few cells seen through a doorway whose own cells
    were not) touches none: it is not yet a room."""
    kept = [k for k, area in enumerate(areas) if area >= MIN_ROOM_AREA - 1e-9]
    return kept or [int(np.argmax(areas))]
