"""Build a run's agent from its ``RunConfig``: perception, text encoder and ranker (``make_backend``), then the
agent over them (``make_agent``): the same for ``hsgon episode``, a benchmark worker and a robot integrator.

A backend profile is only data (``hsgon_local.config.profiles``); this module turns a resolved config into
objects (the room layer's namer too: a ``TextRoomNamer`` over the run's text encoder, so no ranker is asked to name
rooms). Nothing heavy is imported until an adapter's ``build()`` runs, and a missing package surfaces as
that adapter's one-line error naming the extra to install. The capabilities that join two roles are wired
here, once, through their Protocols: a model LVLM gets the per-object answer cache and a model ranker the
semantic fallback (``ModelBacked``), and a segmenter that segments fitted surfaces takes the run's own
surface source (``SurfaceConsumer`` / ``SurfaceSource``).
"""

from __future__ import annotations

from dataclasses import dataclass

from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent, PerceptionCache
from hsgon_local.config.adapter_registry import BuildContext
from hsgon_local.config.run_config import RunConfig
from hsgon_local.perception.lvlm_cache import InstanceCachedLVLM
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.rankers import FallbackRanker, RoomNamer, SemanticRanker, TextRoomNamer
from hsgon_local.types.interfaces import ModelBacked, Ranker, SurfaceConsumer, SurfaceSource, TextEncoder


@dataclass
class Backend:
    config: RunConfig
    perception: Perception
    text_encoder: TextEncoder
    ranker: Ranker
    room_namer: RoomNamer | None = None  # names the agent's rooms (the room layer's, not the ranker's job)

    def describe(self) -> dict[str, str]:
        return {
            "profile": self.config.backend,
            "perception": self.config.perception,
            "detector": self.config.detector.label(),
            "lvlm": self.config.lvlm.label(),
            "segmenter": self.config.segmenter.label(),
            "text_encoder": self.config.text_encoder.label(),
            "ranker": self.config.ranker_label(),
            **({"image_encoder": self.config.image_encoder.label()} if self.config.image_encoder is not None else {}),
        }


def share_fitted_surfaces(perception: Perception) -> None:
    """The depth-plane segmenter segments the surfaces the support namer fitted: hand it the run's own namer,
    so each frame is fitted once (it keeps a source of its own when the LVLM is another model)."""
    if isinstance(perception.segmenter, SurfaceConsumer) and isinstance(perception.lvlm, SurfaceSource):
        perception.segmenter.use_surfaces_of(perception.lvlm)


def make_backend(config: RunConfig, text_encoder: TextEncoder | None = None) -> Backend:
    """Build every role of a run. ``text_encoder`` may be passed in (tests, a worker's shared encoder)."""
    encoder = text_encoder or config.text_encoder.build(BuildContext(seed=config.seed))
    context = BuildContext(text_encoder=encoder, seed=config.seed)
    lvlm = config.lvlm.build(context)
    if config.lvlm_cache and isinstance(config.lvlm, ModelBacked):
        lvlm = InstanceCachedLVLM(lvlm)  # one model query per object instance, whichever model serves it
    image_encoder = config.image_encoder.build(context) if config.image_encoder is not None else None
    perception = Perception(config.detector.build(context), lvlm, config.segmenter.build(context), image_encoder)
    share_fitted_surfaces(perception)
    ranker = config.ranker.build(context)
    if isinstance(config.ranker, ModelBacked):
        ranker = FallbackRanker(ranker, SemanticRanker(encoder))
    return Backend(config, perception, encoder, ranker, TextRoomNamer(encoder))


def make_agent(backend: Backend, cache: PerceptionCache | None = None) -> HSGONAgent:
    """The HSG-ON agent over a built backend, under the run's protocol (scan step, arrive tolerance)."""
    protocol = backend.config.protocol
    agent_config = AgentConfig(scan_step_deg=protocol.scan_step_deg, arrive_tolerance=protocol.arrive_tolerance)
    return HSGONAgent(backend.perception, backend.ranker, agent_config, cache=cache, room_namer=backend.room_namer)
