"""Build the collaborators of a run from its ``RunConfig``: perception, text encoder, ranker.

A backend profile is only a table (``hsgon_local.config.adapter_configs``); this module turns a resolved
config into objects. Nothing heavy is imported until an adapter's ``build()`` runs, and a missing
package surfaces as that adapter's one-line error naming the extra to install.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hsgon_local.agent.hsgon_agent import Perception
from hsgon_local.config.run_config import BuildContext, RunConfig
from hsgon_local.perception.lvlm_cache import InstanceCachedLVLM
from hsgon_local.ranking.rankers import FallbackRanker, SemanticRanker
from hsgon_local.types.interfaces import Ranker, TextEncoder


@dataclass
class Backend:
    config: RunConfig
    perception: Perception
    text_encoder: TextEncoder
    ranker: Ranker

    def describe(self) -> dict[str, str]:
        return {
            "profile": self.config.backend,
            "perception": self.config.perception,
            "detector": self.config.detector.label(),
            "lvlm": self.config.lvlm.label(),
            "segmenter": self.config.segmenter.label(),
            "text_encoder": self.config.text_encoder.label(),
            "ranker": self.config.ranker_label(),
        }


def is_model_adapter(config: Any) -> bool:
    return bool(getattr(type(config), "is_model", False))


def _share_fitted_surfaces(perception: Perception) -> None:
    """The depth-plane segmenter segments the surfaces the support namer fitted: hand it the run's own namer,
    so each frame is fitted once (it keeps a namer of its own when the LVLM is another model)."""
    segmenter, lvlm = perception.segmenter, perception.lvlm
    if getattr(segmenter, "surfaces", None) is not None and callable(getattr(lvlm, "surfaces_in", None)):
        segmenter.surfaces = lvlm  # type: ignore[attr-defined]


def make_backend(config: RunConfig, text_encoder: TextEncoder | None = None) -> Backend:
    """Build every role of a run. ``text_encoder`` may be passed in (tests, a worker's shared encoder)."""
    encoder = text_encoder or config.text_encoder.build(BuildContext(seed=config.seed))
    context = BuildContext(text_encoder=encoder, seed=config.seed)
    lvlm = config.lvlm.build(context)
    if config.lvlm_cache and is_model_adapter(config.lvlm):
        lvlm = InstanceCachedLVLM(lvlm)  # one model query per object instance, whichever model serves it
    perception = Perception(config.detector.build(context), lvlm, config.segmenter.build(context))
    _share_fitted_surfaces(perception)
    ranker = config.ranker.build(context)
    if is_model_adapter(config.ranker):
        ranker = FallbackRanker(ranker, SemanticRanker(encoder))
    return Backend(config, perception, encoder, ranker)
