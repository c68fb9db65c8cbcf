"""A per-instance answer cache in front of any workspace LVLM (GPT-4o, a llama.cpp VLM, ...).

The agent keys each detection by the graph object it matches (``None`` for one not yet in the graph)
and, after merging a frame, tells the cache which object each freshly named detection became. A
detection whose object already has an answer costs no model query: each instance is asked about once
per episode, however often it is seen (the paper's 16.3 queries per episode assume no such cache).
Keys are graph ids, which restart every episode, so ``reset`` clears the cache at each episode start.
"""

from __future__ import annotations

from collections.abc import Sequence

from hsgon_local.types import Detection, Observation
from hsgon_local.types.interfaces import WorkspaceLVLM, usage_of


class InstanceCachedLVLM:
    def __init__(self, inner: WorkspaceLVLM) -> None:
        self.inner = inner
        self.name = inner.name
        self._answers: dict[str, str] = {}
        self._hits = 0

    def reset(self, seed: int) -> None:
        self._answers.clear()

    def remember(self, instance_key: str, workspace: str) -> None:
        self._answers.setdefault(instance_key, workspace)

    def infer(self, observation: Observation, detections: Sequence[Detection],
              instance_keys: Sequence[str | None] | None = None) -> dict[int, str]:
        keys = list(instance_keys) if instance_keys is not None else [None] * len(detections)
        if len(keys) != len(detections):
            raise ValueError(f"{len(keys)} instance keys for {len(detections)} detections")
        answers: dict[int, str] = {}
        todo: list[int] = []
        for i, key in enumerate(keys):
            if key is not None and key in self._answers:
                answers[i] = self._answers[key]
                self._hits += 1
            else:
                todo.append(i)
        if todo:
            fresh = self.inner.infer(observation, [detections[i] for i in todo])
            answers.update({todo[j]: name for j, name in fresh.items()})
        return answers

    def pop_usage(self) -> dict[str, float]:
        usage = usage_of(self.inner)
        usage["cache_hits"] = usage.get("cache_hits", 0.0) + self._hits
        self._hits = 0
        return usage
