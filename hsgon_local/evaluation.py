"""The episode runner and its metrics (DESIGN.md section 4).

The runner owns the environment, the success check and SPL; the agent only sees
observations. Protocol: a 360° scan at the start and after each movement, top-1 workspace,
at most 5 movement steps, success when the agent stands within 1.2 m (horizontal) of any
instance of the target type after a movement. Distance-constrained: each movement stops
after 1.2 m and the effective depth range is 1.2 m. Unconstrained: no movement limit and a
10 m depth range (long-range depth / LiDAR; iTHOR rooms are smaller than that).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.navigation import HSGONAgent, NavigateTo, Rotate
from hsgon_local.scenes import Scene
from hsgon_local.types import Pose
from hsgon_local.vocabulary import natural_name

SUCCESS_DISTANCE = 1.2
MAX_STEPS = 5
SCAN_HORIZON = 30.0  # camera pitch while scanning: 30° down sees counter and table tops from 0.5 m on


@dataclass(frozen=True)
class Setting:
    name: str
    max_step_metres: float | None
    depth_range: float | None


SETTINGS = {
    "constrained": Setting("constrained", 1.2, 1.2),
    "unconstrained": Setting("unconstrained", None, 10.0),
}


@dataclass(frozen=True)
class EpisodeSpec:
    scene: str
    target: str  # an AI2-THOR object type, e.g. "Bread"
    episode_id: str = ""
    start: Pose | None = None
    category: str = ""  # "small/movable" or "large/stationary"
    seed: int = 0


class EpisodeError(ValueError):
    """An episode that can't be run as asked (unknown target, target absent, start already at the target)."""


def target_positions(scene: Scene, target: str) -> np.ndarray:
    """(N, 2) x, z of every instance of the target type; a clear error when there is none."""
    instances = scene.objects_of_type(target)
    if not instances:
        folded = {t.lower(): t for t in scene.types}
        close = difflib.get_close_matches(target.lower().replace(" ", ""), list(folded), n=1)
        hint = f" (did you mean {folded[close[0]]!r}?)" if close else ""
        raise EpisodeError(
            f"target {target!r} is not in scene {scene.name}{hint}; its object types are: {', '.join(scene.types)}"
        )
    return np.array([(o.aabb_center[0], o.aabb_center[2]) for o in instances])


def distance_to_target(x: float, z: float, targets: np.ndarray) -> float:
    return float(np.min(np.hypot(targets[:, 0] - x, targets[:, 1] - z)))


def shortest_path_length(env: OfflineEnvironment, start: tuple[float, float], targets: np.ndarray) -> float:
    """Geodesic grid distance from the start to the nearest reachable point within 1.2 m of a target."""
    distances = env.grid.geodesic_distances(start)
    points = env.grid.points
    near = np.min(np.hypot(points[:, None, 0] - targets[None, :, 0], points[:, None, 1] - targets[None, :, 1]), axis=1)
    reachable_goal = (near <= SUCCESS_DISTANCE) & np.isfinite(distances)
    if not reachable_goal.any():
        raise EpisodeError("no reachable point lies within 1.2 m of the target: the episode can't succeed")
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
    env: OfflineEnvironment,
    agent: HSGONAgent,
    spec: EpisodeSpec,
    setting: Setting,
    max_steps: int = MAX_STEPS,
    scan_horizon: float = SCAN_HORIZON,
) -> EpisodeResult:
    """One episode; the agent's timer is reset first so the result holds this episode's time only."""
    scene = env.scenes[spec.scene]
    targets = target_positions(scene, spec.target)
    start_pose = spec.start or scene.agent_start
    observation = env.reset(spec.scene, Pose(start_pose.x, start_pose.y, start_pose.z, start_pose.yaw, scan_horizon))
    start = env.pose.xz
    if distance_to_target(*start, targets) <= SUCCESS_DISTANCE:
        raise EpisodeError(f"the start {start} is already within {SUCCESS_DISTANCE} m of a {spec.target}")
    shortest = shortest_path_length(env, start, targets)
    agent.timer.reset()
    agent.config.depth_range = setting.depth_range  # the setting fixes the sensor's effective range
    agent.reset(natural_name(spec.target), env.grid, seed=spec.seed)
    steps: list[dict[str, Any]] = []
    success = False
    fallbacks = 0
    with agent.timer.span("episode", "runner") as episode_span:
        while len(steps) < max_steps and not success:
            action = agent.act(observation)
            if isinstance(action, Rotate):
                with agent.timer.span("render", "offline"):
                    observation = env.rotate(action.degrees)
                continue
            with agent.timer.span("move", "planner"):
                walked, cut = _move(env, action, setting)
            gap = distance_to_target(*env.pose.xz, targets)
            success = gap <= SUCCESS_DISTANCE
            fallback = action.ranking.fallback if action.ranking else None
            fallbacks += fallback is not None
            steps.append(_step_record(len(steps) + 1, action, walked, cut, env, gap, success, fallback))
            with agent.timer.span("render", "offline"):
                observation = env.look_at(*action.look_at)
    timing = {stage: totals.to_dict() for stage, totals in agent.timer.totals().items()}
    return EpisodeResult(
        spec=spec,
        ranker=agent.ranker.name,
        setting=setting.name,
        success=success,
        spl=spl(success, shortest, env.distance_walked),
        shortest_path=shortest,
        path_length=env.distance_walked,
        steps=steps,
        queries=_query_counts(timing),
        fallbacks=fallbacks,
        graph=agent.graph.to_paper_dict(),
        timing=timing,
        seconds=episode_span.seconds,
    )


def _move(env: OfflineEnvironment, action: NavigateTo, setting: Setting) -> tuple[float, bool]:
    path = env.grid.path(env.pose.xz, action.point)
    walked = env.follow_path(path, setting.max_step_metres)
    return walked, math.dist(env.pose.xz, action.point) > 1e-6


def _step_record(
    number: int, action: NavigateTo, walked: float, cut: bool, env: OfflineEnvironment, gap: float, success: bool,
    fallback: str | None,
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
    }


def _query_counts(timing: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Deterministic model-use counts: frames, LVLM objects asked, segment and rank queries, tokens."""
    picks = {
        "frames": ("detect", "frames"),
        "lvlm_objects": ("lvlm", "objects"),
        "lvlm_requests": ("lvlm", "requests"),
        "lvlm_prompt_tokens": ("lvlm", "prompt_tokens"),
        "lvlm_completion_tokens": ("lvlm", "completion_tokens"),
        "segment_queries": ("segment", "queries"),
        "rank_decisions": ("rank", "decisions"),
        "llm_requests": ("rank", "requests"),
        "llm_prompt_tokens": ("rank", "prompt_tokens"),
        "llm_completion_tokens": ("rank", "completion_tokens"),
    }
    counts = {}
    for key, (stage, counter) in picks.items():
        value = timing.get(stage, {}).get(counter)
        if value is not None:
            counts[key] = int(value) if float(value).is_integer() else value
    return counts
