"""The small interfaces every adapter and environment implements.

The agent receives collaborators that satisfy these Protocols; nothing in the core knows
which model (or simulator) sits behind them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from hsgon_local.types import Action, AgentSummary, Detection, FittedSurface, Observation, Pose, Ranking, Segment

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
    from hsgon_local.mapping.grid import ReachableGrid
    from hsgon_local.types.protocol import Setting
    from hsgon_local.world.truth import SceneTruth


@runtime_checkable
class Detector(Protocol):
    """Finds objects in a frame: labels, boxes, optional masks."""

    name: str

    def detect(self, observation: Observation) -> list[Detection]: ...


@runtime_checkable
class WorkspaceLVLM(Protocol):
    """Names the workspace (container-like surface) each detection sits on, in words."""

    name: str

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]: ...


@runtime_checkable
class Segmenter(Protocol):
    """Segments the regions a text names (LangSAM-style): one Segment per instance found."""

    name: str

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]: ...


@runtime_checkable
class TextEncoder(Protocol):
    """Embeds short texts; rows are L2-normalised so a dot product is a cosine."""

    name: str

    def encode(self, texts: Sequence[str]) -> np.ndarray: ...


@runtime_checkable
class ImageEncoder(Protocol):
    """Embeds the image region of each box (x1, y1, x2, y2 in frame pixels) of a frame: one L2-normalised row per
    box, so a dot product is a cosine; instance association compares these (``graph.association.OBJECT_MATCH_COSINE``)."""

    name: str

    def encode_images(self, observation: Observation, boxes: Sequence[Sequence[float]]) -> np.ndarray: ...


@runtime_checkable
class Ranker(Protocol):
    """Orders the places in the graph by how likely they hold the target, best first."""

    name: str

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking: ...


@runtime_checkable
class Environment(Protocol):
    """What the episode runner needs from a world, simulated or real.

    The runner speaks to a world only through these members; the offline box world, AI2-THOR and a
    robot log all implement them. Ground truth (where the target is) is not part of it: that is the
    evaluator's, see ``GroundTruthSource``.
    """

    name: str  # for timing spans and results ("offline", "ai2thor", ...)

    def reset(self, scene: str, pose: Pose | None = None) -> Observation:
        """Load a scene (or a room of a house) and place the agent; ``None`` means the scene's own start."""
        ...

    def start_pose(self, scene: str) -> Pose:
        """The scene's default agent start (an episode without a start of its own begins there)."""
        ...

    def observe(self) -> Observation: ...

    def rotate(self, degrees: float) -> Observation: ...

    def look_at(self, x: float, z: float) -> Observation:
        """Turn in place to face a world point on the floor."""
        ...

    def follow_path(self, path: Sequence[tuple[float, float]], max_metres: float | None = None) -> float:
        """Walk a free-space path (cut after ``max_metres``); the metres really walked."""
        ...

    @property
    def grid(self) -> ReachableGrid:
        """The free-space map the agent plans on (a robot's occupancy map; the simulator's reachable grid)."""
        ...

    @property
    def pose(self) -> Pose: ...

    @property
    def distance_walked(self) -> float: ...


@runtime_checkable
class Agent(Protocol):
    """What the episode runner drives (habitat-lab's ``reset`` / ``act`` shape, plus ``summary``).

    The runner resets the agent for an episode, hands it each observation and carries out the ``Rotate`` or
    ``NavigateTo`` it answers; at the end it records ``summary()`` (the ranker's name, the graph, the agent's
    stage timings and query counts) beside its own timings of the environment. It never reads the agent's
    attributes, so any object with these three members runs the protocol (``HSGONAgent``, a test's fake).
    """

    def reset(self, target: str, grid: ReachableGrid | None, setting: Setting | None = None, seed: int = 0) -> None:
        """A new episode: the target's name, the free-space map, the setting (its depth range) and a seed. With
        ``map = "observed"`` the grid is None and the runner adds ``grid_size=`` (the lattice spacing): the agent
        builds its own map and each ``NavigateTo`` carries the path it planned on it."""
        ...

    def act(self, observation: Observation) -> Action: ...

    def summary(self) -> AgentSummary:
        """The episode since the last ``reset``."""
        ...


@runtime_checkable
class GroundTruthSource(Protocol):
    """An environment that can tell the evaluator (never the agent) where the objects of its scene are."""

    def truth(self) -> SceneTruth: ...


# ---------------------------------------------------------------- optional capabilities
# Adapters may declare these; the agent checks them once, when it is built (no getattr on every call).


@runtime_checkable
class Closable(Protocol):
    """Holds an outside resource (a live simulator's controller and socket): closed when the run is done."""

    def close(self) -> None: ...


@runtime_checkable
class Resettable(Protocol):
    """Holds per-episode state (a seeded RNG, a KV cache): reset at every episode start."""

    def reset(self, seed: int) -> None: ...


@runtime_checkable
class UsageReporting(Protocol):
    """Counts model use (requests, tokens, cache hits); ``pop_usage`` returns and clears the counters."""

    def pop_usage(self) -> dict[str, float]: ...


@runtime_checkable
class PoseAware(Protocol):
    """Wants the agent's pose before each decision (e.g. the nearest-workspace baseline)."""

    def set_pose(self, pose: Pose) -> None: ...


@runtime_checkable
class ExplorationAware(Protocol):
    """Wants what the agent knows of free space before each decision (e.g. the VLFM-style frontier baseline):
    its planning grid, the positions it has scanned from, the setting's depth range (None: unlimited) and, when
    the agent keeps its own occupancy map (``map = "observed"``), which grid points are its frontiers (free cells
    with an unknown neighbour; None with a given map, where the ranker draws its own from the depth range)."""

    def set_exploration(self, grid: ReachableGrid, scan_positions: Sequence[tuple[float, float]],
                        depth_range: float | None, frontier: np.ndarray | None = None) -> None: ...


@runtime_checkable
class UsesDetections(Protocol):
    """A segmenter that refines the frame's own detections (depth-plane) instead of detecting again."""

    def use_detections(self, detections: Sequence[Detection]) -> None: ...


@runtime_checkable
class InstanceKeyed(Protocol):
    """An LVLM front that takes the graph object each detection matches and remembers answers per object."""

    def remember(self, instance_key: str, workspace: str) -> None: ...


@runtime_checkable
class SurfaceSource(Protocol):
    """Fits horizontal surfaces under a frame's detections (the ``support`` namer); a fit of the frame it last
    measured is answered without fitting again."""

    def surfaces_in(self, observation: Observation, detections: Sequence[Detection]) -> Sequence[FittedSurface]: ...


@runtime_checkable
class SurfaceConsumer(Protocol):
    """A segmenter that segments the surfaces a ``SurfaceSource`` fitted (``depth-plane``): a run hands it the
    LVLM when that is a source, so each frame is fitted once (``agent.assembly.share_fitted_surfaces``)."""

    def use_surfaces_of(self, source: SurfaceSource) -> None: ...


# ---------------------------------------------------------------- capabilities of adapter configs


@runtime_checkable
class ModelBacked(Protocol):
    """The config of an adapter that asks a learned model at run time (llama.cpp, an OpenAI-compatible server, a
    torch network), whose answers are slow and may fail: a run keeps one answer per object instance for such an
    LVLM and gives such a ranker the semantic fallback (``agent.assembly.make_backend``)."""

    def model_name(self) -> str:
        """The model that answers, as messages name it (a file's base name, a server's model name)."""
        ...


def usage_of(adapter: object) -> dict[str, float]:
    """Counters an adapter accumulated since last asked, or nothing when it keeps none."""
    return dict(adapter.pop_usage()) if isinstance(adapter, UsageReporting) else {}


class RankerError(RuntimeError):
    """A model-backed ranker could not give a usable answer (timeout, empty or unknown list).

    The agent catches it and falls back to the semantic ranker, recording why in the episode.
    """


class BackendError(RuntimeError):
    """A model backend that can't serve at all (a missing key, a refused request, a dead server).

    ``fatal`` means retrying or falling back can't help and the user must fix something; the
    CLI prints the message as one line (exit 2 when fatal, else 1).
    """

    fatal: bool = False
