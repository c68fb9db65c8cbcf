"""The optional image-encoder role: off by default (the default run's data and digest have no trace of it),
selectable by name, and when present each detection's embedding reaches the graph, where association asks it
to agree (docs/protocol.md's cosine rule)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent, Perception
from hsgon_local.config.run_config import ConfigError, RunConfig, make_run_config, profile, with_adapter
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.ranking.rankers import RandomRanker
from hsgon_local.types import Observation, Pose
from hsgon_local.types.interfaces import ImageEncoder
from hsgon_local.types.protocol import Setting


class FixedEncoder:
    """An ImageEncoder giving every box of a call the same unit vector, the next call another one."""

    name = "fixed"

    def __init__(self, orthogonal_each_call: bool) -> None:
        self.calls, self.orthogonal = 0, orthogonal_each_call

    def encode_images(self, observation: Observation, boxes: Sequence[Sequence[float]]) -> np.ndarray:
        axis = self.calls % 8 if self.orthogonal else 0
        self.calls += 1
        return np.tile(np.eye(8, dtype=np.float32)[axis], (len(boxes), 1))


def test_the_role_is_off_by_default_and_leaves_the_config_data_as_it_was():
    config = profile("local")
    assert config.image_encoder is None and "image_encoder" not in config.to_dict()
    assert "image_encoder" not in config.adapters()
    chosen = with_adapter(config, "image_encoder", "openclip-image")
    assert chosen.to_dict()["image_encoder"]["type"] == "openclip-image"
    assert RunConfig.from_dict(chosen.to_dict()).image_encoder == chosen.image_encoder
    assert with_adapter(chosen, "image_encoder", "none").to_dict() == config.to_dict()
    with pytest.raises(ConfigError, match="unknown image_encoder"):
        with_adapter(config, "image_encoder", "minilm")
    with pytest.raises(ConfigError, match="image_encoder"):
        RunConfig.from_dict({**config.to_dict(), "image_encoder": {"type": "oracle-detector"}})
    assert make_run_config("local", "semantic").to_dict() == config.to_dict()


def test_embeddings_reach_the_graph_and_disagreeing_ones_keep_instances_apart(ithor_scenes):
    assert isinstance(FixedEncoder(False), ImageEncoder)
    env = OfflineEnvironment(ithor_scenes)
    start = ithor_scenes["FloorPlan1"].agent_start
    views = [env.reset("FloorPlan1", Pose(start.x, start.y, start.z, start.yaw, 30.0)) for _ in range(2)]
    objects = {}
    for orthogonal in (False, True):
        encoder = FixedEncoder(orthogonal)
        agent = HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter(), encoder),
                           RandomRanker(), AgentConfig())
        agent.reset("pot", env.grid, setting=Setting("test", None, 10.0))
        for view in views:  # the same frame twice: the same instances, seen again
            agent.integrate(view)
        assert encoder.calls == 2 and all(o.embedding is not None for o in agent.graph.objects.values())
        assert agent.timer.totals()["embed"].calls == 2
        objects[orthogonal] = len(agent.graph.objects)
    plain = HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), RandomRanker())
    plain.reset("pot", env.grid, setting=Setting("test", None, 10.0))
    for view in views:
        plain.integrate(view)
    assert objects[False] == len(plain.graph.objects)  # agreeing embeddings: associated as without them
    assert objects[True] == 2 * len(plain.graph.objects)  # orthogonal ones: every second sighting is new
