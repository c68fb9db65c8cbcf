"""The evaluator's view of a scene: where every object really is.

Only the episode runner, the metrics and the oracle reference ranker built by the runner read
this; the agent never receives it. An offline scene, a live AI2-THOR controller's metadata or a
labelled robot log can all produce one, so one runner serves them all.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hsgon_local.types.errors import UserError


class EpisodeError(UserError, ValueError):
    """An episode that can't be run as asked (unknown target, target absent, start already at the target)."""


@dataclass(frozen=True)
class TruthObject:
    id: str
    type: str
    center: tuple[float, float, float]  # the axis-aligned box centre, metres
    size: tuple[float, float, float]


@dataclass(frozen=True)
class SceneTruth:
    """Every object of one scene with its box: the evaluator-side object of an episode."""

    scene: str
    objects: tuple[TruthObject, ...]

    @classmethod
    def from_scene(cls, scene: object) -> SceneTruth:
        """From a ``hsgon_local.world.scenes.Scene`` (the offline world and exported AI2-THOR rooms)."""
        objects = tuple(TruthObject(o.id, o.type, tuple(o.aabb_center), tuple(o.aabb_size))  # type: ignore[attr-defined]
                        for o in scene.objects)  # type: ignore[attr-defined]
        return cls(scene.name, objects)  # type: ignore[attr-defined]

    @property
    def types(self) -> list[str]:
        return sorted({o.type for o in self.objects})

    def instances(self, target: str) -> list[TruthObject]:
        return [o for o in self.objects if o.type == target]

    def target_positions(self, target: str) -> np.ndarray:
        """(N, 2) x, z of every instance of the target type (box centres); a clear error when there is none."""
        instances = self.instances(target)
        if not instances:
            raise EpisodeError(f"target {target!r} is not in scene {self.scene}{_did_you_mean(target, self.types)}; "
                               f"its object types are: {', '.join(self.types)}")
        return np.array([(o.center[0], o.center[2]) for o in instances])


def _did_you_mean(name: str, known: Sequence[str]) -> str:
    folded = {t.lower(): t for t in known}
    close = difflib.get_close_matches(name.lower().replace(" ", ""), list(folded), n=1)
    return f" (did you mean {folded[close[0]]!r}?)" if close else ""
