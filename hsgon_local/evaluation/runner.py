"""The episode runner and its metrics (docs/protocol.md).

The runner owns the environment, the success check and SPL; the agent only sees observations, and
the ground truth comes from a separate evaluator-side object (``SceneTruth``), never the agent's.
It speaks to a world only through the ``Environment`` Protocol, so the offline world, AI2-THOR and
a robot log share it, and to the agent only through the ``Agent`` Protocol (``reset``, ``act``,
``summary``); it times the environment's spans (render, move, the whole episode) on its own timer.

Protocol: a 360° scan at the start and after each movement, top-1 workspace,
at most 5 movement steps, success when the agent stands within 1.2 m (horizontal) of any instance
of the target type after a movement. Distance-constrained: each movement stops after 1.2 m and the
effective depth range is 1.2 m. Unconstrained: no movement limit and a 10 m depth range.

Map modes (``map``): with ``given`` the agent is handed the environment's reachable grid and the runner
plans each move on it (the paper's room protocol). With ``observed`` the agent gets no map: it builds its own
from depth, and each ``NavigateTo`` carries the path it planned on it; the runner walks that path on the
environment, which refuses a step onto a point that isn't really reachable and ends the move there (the step
record says ``blocked``). Either way the evaluator's shortest path and success use the full grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsgon_local.mapping.grid import ReachableGrid, cut_movement
from hsgon_local.types import NavigateTo, Pose, Rotate
from hsgon_local.types.interfaces import Agent, Environment, GroundTruthSource
from hsgon_local.types.protocol import MAP_MODES, SETTINGS, Setting
from hsgon_local.types.timing import Timer, combined_timing, totals_dict
from hsgon_local.types.vocabulary import natural_name
from hsgon_local.world.truth import EpisodeError, SceneTruth

__all__ = ["SETTINGS", "Setting", "EpisodeError", "EpisodeSpec", "EpisodeResult", "run_episode"]

SUCCESS_DISTANCE = 1.2
MAX_STEPS = 5
START_TOLERANCE = 1.0  # metres between an episode's start and the free-space point it snaps to
SCAN_HORIZON = 30.0  # camera pitch while scanning: 30° down sees counter and table tops from 0.5 m on


@dataclass(frozen=True)
class EpisodeSpec:
    scene: str
    target: str  # an AI2-THOR object type, e.g. "Bread"
    episode_id: str = ""
    start: Pose | None = None
    category: str = ""  # "small/movable" or "large/stationary"
    seed: int = 0


def target_positions(truth: SceneTruth, target: str) -> np.ndarray:
    """(N, 2) x, z of every instance of the target type; a clear error when there is none."""
    return truth.target_positions(target)


def distance_to_target(x: float, z: float, targets: np.ndarray) -> float:
    return float(np.min(np.hypot(targets[:, 0] - x, targets[:, 1] - z)))


def shortest_path_length(grid: ReachableGrid, start: tuple[float, float], targets: np.ndarray,
                         success_distance: float = SUCCESS_DISTANCE) -> float:
    """Geodesic grid distance from the start to the nearest reachable point within 1.2 m of a target."""
    distances = grid.geodesic_distances(start)
    points = grid.points
    near = np.min(np.hypot(points[:, None, 0] - targets[None, :, 0], points[:, None, 1] - targets[None, :, 1]), axis=1)
    reachable_goal = (near <= success_distance) & np.isfinite(distances)
    if not reachable_goal.any():
        raise EpisodeError(f"no reachable point lies within {success_distance} m of the target: the episode can't succeed")
    return float(distances[reachable_goal].min())


def spl(success: bool, shortest: float, walked: float) -> float:
    if not success:
        return 0.0
    return shortest / max(walked, shortest) if max(walked, shortest) > 0 else 1.0


@dataclass
class EpisodeResult:
    spec: EpisodeSpec
    ranker: str
    setting: str
    success: bool
    spl: float
    shortest_path: float
    path_length: float
    steps: list[dict[str, Any]] = field(default_factory=list)
    queries: dict[str, float] = field(default_factory=dict)
    fallbacks: int = 0
    graph: dict[str, list[str]] = field(default_factory=dict)
    timing: dict[str, dict[str, Any]] = field(default_factory=dict)
    seconds: float = 0.0

    def to_json(self, with_timing: bool = True) -> dict[str, Any]:
        """Everything but wall time is a pure function of the inputs; ``with_timing=False`` gives the
        byte-reproducible part, for result files."""
        record = {
            "episode_id": self.spec.episode_id,
            "scene": self.spec.scene,
            "target": self.spec.target,
            "category": self.spec.category,
            "ranker": self.ranker,
            "setting": self.setting,
            "success": self.success,
            "spl": round(self.spl, 6),
            "shortest_path": round(self.shortest_path, 6),
            "path_length": round(self.path_length, 6),
            "num_steps": len(self.steps),
            "steps": self.steps,
            "queries": self.queries,
            "fallbacks": self.fallbacks,
            "graph": self.graph,
        }
        if with_timing:
            record["seconds"] = round(self.seconds, 6)
            record["timing"] = self.timing
        return record


def run_episode(
    env: Environment,
    agent: Agent,
    spec: EpisodeSpec,
    setting: Setting,
    max_steps: int = MAX_STEPS,
    scan_horizon: float = SCAN_HORIZON,
    truth: SceneTruth | None = None,
    success_distance: float = SUCCESS_DISTANCE,
    map_mode: str = "given",
) -> EpisodeResult:
    """One episode: the agent is reset for it, so the result holds this episode's time only.

    ``truth`` is the evaluator's view of the scene; by default the environment's (``env.truth()``). ``map_mode``:
    ``given`` hands the agent the environment's grid, ``observed`` none (module docstring)."""
    if map_mode not in MAP_MODES:
        raise ValueError(f"map_mode must be one of {', '.join(MAP_MODES)}, got {map_mode!r}")
    start_pose = spec.start or env.start_pose(spec.scene)
    observation = env.reset(spec.scene, Pose(start_pose.x, start_pose.y, start_pose.z, start_pose.yaw, scan_horizon))
    truth = truth or _truth_of(env)
    targets = target_positions(truth, spec.target)
    start = env.pose.xz
    if math.dist(start, start_pose.xz) > START_TOLERANCE:
        raise EpisodeError(f"the start ({start_pose.x:.2f}, {start_pose.z:.2f}) of {spec.episode_id or spec.scene} lies "
                           f"{math.dist(start, start_pose.xz):.2f} m from the free space of {spec.scene}: give a start "
                           "inside the room")
    if distance_to_target(*start, targets) <= success_distance:
        raise EpisodeError(f"the start {start} is already within {success_distance} m of a {spec.target}")
    shortest = shortest_path_length(env.grid, start, targets, success_distance)
    if map_mode == "given":
        agent.reset(natural_name(spec.target), env.grid, setting=setting, seed=spec.seed)
    else:  # the lattice spacing only: what the agent plans on it builds itself
        agent.reset(natural_name(spec.target), None, setting=setting, seed=spec.seed, grid_size=env.grid.grid_size)
    timer = Timer()
    env_name = env.name
    steps: list[dict[str, Any]] = []
    success = False
    fallbacks = 0
    with timer.span("episode", "runner") as episode_span:
        while len(steps) < max_steps and not success:
            action = agent.act(observation)
            if isinstance(action, Rotate):
                with timer.span("render", env_name):
                    observation = env.rotate(action.degrees)
                continue
            if not isinstance(action, NavigateTo):
                raise TypeError(f"the agent answered {type(action).__name__}: act() must return a Rotate or a NavigateTo")
            with timer.span("move", "planner"):
                walked, cut, blocked = _move(env, action, setting, map_mode)
            gap = distance_to_target(*env.pose.xz, targets)
            success = gap <= success_distance
            fallback = action.ranking.fallback if action.ranking else None
            fallbacks += fallback is not None
            steps.append(_step_record(len(steps) + 1, action, walked, cut, env, gap, success, fallback, blocked))
            with timer.span("render", env_name):
                observation = env.look_at(*action.look_at)
    summary = agent.summary()
    return EpisodeResult(
        spec=spec,
        ranker=summary.ranker,
        setting=setting.name,
        success=success,
        spl=spl(success, shortest, env.distance_walked),
        shortest_path=shortest,
        path_length=env.distance_walked,
        steps=steps,
        queries=summary.queries,
        fallbacks=fallbacks,
        graph=summary.graph,
        timing=combined_timing(summary.timing, totals_dict(timer)),
        seconds=episode_span.seconds,
    )


def _truth_of(env: Environment) -> SceneTruth:
    if not isinstance(env, GroundTruthSource):
        raise TypeError(f"{type(env).__name__} gives no ground truth: pass run_episode(..., truth=SceneTruth(...))")
    return env.truth()


def _move(env: Environment, action: NavigateTo, setting: Setting, map_mode: str) -> tuple[float, bool, bool | None]:
    """Walk one move: metres walked, whether it stopped short of the goal, and (observed map only) whether the
    environment refused a step of the agent's own path."""
    if map_mode == "given":
        walk = cut_movement(env.grid.path(env.pose.xz, action.point), setting.max_step_metres, setting.constrained_rule)
        walked = env.follow_path(walk)
        return walked, math.dist(env.pose.xz, action.point) > 1e-6, None
    if action.path is None:
        raise ValueError(f"a {action.kind} move on the observed map carries no path: the agent plans it on its own map")
    walk = cut_movement(action.path, setting.max_step_metres, setting.constrained_rule)
    walked = env.follow_path(walk)
    return walked, math.dist(env.pose.xz, action.point) > 1e-6, math.dist(env.pose.xz, walk[-1]) > 1e-6


def _step_record(
    number: int, action: NavigateTo, walked: float, cut: bool, env: Environment, gap: float, success: bool,
    fallback: str | None, blocked: bool | None = None,
) -> dict[str, Any]:
    def brief(candidate: Any) -> dict[str, Any] | None:
        if candidate is None:
            return None
        return {"id": candidate.node_id, "name": candidate.name, "score": round(candidate.score, 6)}

    candidates = action.ranking.candidates if action.ranking else []
    return {
        "step": number,
        "kind": action.kind,
        "goal": brief(candidates[0]) if candidates else {"id": None, "name": "explore", "score": None},
        "runner_up": brief(candidates[1]) if len(candidates) > 1 else None,
        "target_point": [round(v, 4) for v in action.point],
        "walked": round(walked, 6),
        "cut": cut,
        "position": [round(v, 4) for v in env.pose.xz],
        "distance_to_target": round(gap, 6),
        "success": success,
        "fallback": fallback,
        **({} if blocked is None else {"blocked": blocked}),  # observed map only: the given map's records stay as they were
    }
