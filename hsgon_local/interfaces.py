"""The small interfaces every adapter and environment implements.

The agent receives collaborators that satisfy these Protocols; nothing in the core knows
which model (or simulator) sits behind them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from hsgon_local.types import Detection, Observation, Pose, Ranking, Segment

if TYPE_CHECKING:
    from hsgon_local.graph import HierarchicalSceneGraph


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
class Ranker(Protocol):
    """Orders the places in the graph by how likely they hold the target, best first."""

    name: str

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking: ...


class Environment(Protocol):
    """What the episode runner needs from a world, simulated or real."""

    def reset(self, scene: str, pose: Pose | None = None) -> Observation: ...

    def observe(self) -> Observation: ...

    def rotate(self, degrees: float) -> Observation: ...

    def follow_path(self, path: Sequence[tuple[float, float]], max_metres: float | None = None) -> float: ...

    @property
    def pose(self) -> Pose: ...

    @property
    def distance_walked(self) -> float: ...


def usage_of(adapter: object) -> dict[str, float]:
    """Counters (requests, tokens) an adapter accumulated since last asked, if it keeps any.

    Adapters that talk to a model may define ``pop_usage()``; the agent folds the numbers
    into the timing span of the call that caused them.
    """
    pop = getattr(adapter, "pop_usage", None)
    return dict(pop()) if callable(pop) else {}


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
