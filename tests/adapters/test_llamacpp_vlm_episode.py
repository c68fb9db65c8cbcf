"""A whole episode with the local VLM adapter (faked at the llama_cpp.Llama boundary): the core's
per-instance LVLM cache, keyed by the agent's graph objects, makes each object instance cost one LVLM
query; batched mode asks once per frame."""

from __future__ import annotations

import json
import re

import pytest
from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp import vlm as vlm_module

from hsgon_local.agent.assembly import make_backend
from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import make_run_config
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.types.errors import UserError
from hsgon_local.world.scenes import load_scenes


class FakeVLM:
    def __init__(self) -> None:
        self.questions: list[str] = []

    def create_chat_completion(self, messages, **kwargs):
        text = next(part["text"] for part in messages[0]["content"] if part["type"] == "text")
        self.questions.append(text)
        numbered = re.findall(r"(\d+): ([a-z ]+)", text)
        answer = json.dumps({n: "countertop" for n, _ in numbered}) if numbered else "The countertop."
        return {"choices": [{"message": {"content": answer}}], "usage": {"prompt_tokens": 700, "completion_tokens": 4}}


@pytest.fixture
def fake_vlm(monkeypatch, tmp_path):
    fake = FakeVLM()
    monkeypatch.setattr(vlm_module, "make_chat_handler", lambda family, mmproj: ("handler", family))
    monkeypatch.setattr(runtime, "create_llama", lambda path, **kwargs: fake)
    monkeypatch.setattr(runtime, "make_grammar", lambda schema: ("grammar", schema))
    model = tmp_path / "vlm.gguf"
    model.write_bytes(b"GGUF" + bytes(4096))
    return fake, str(model)


def episode(model: str, mode: str):
    config = make_run_config("local", "semantic", "oracle-boxes", vlm_model=model, mmproj=model, lvlm_mode=mode)
    backend = make_backend(config)
    agent = HSGONAgent(backend.perception, backend.ranker)
    result = run_episode(OfflineEnvironment(load_scenes(None)), agent, EpisodeSpec("DemoKitchen", "Egg"),
                         SETTINGS["unconstrained"])
    return result, agent


def test_per_object_mode_asks_each_instance_once(fake_vlm) -> None:
    fake, model = fake_vlm
    result, agent = episode(model, "per_object")
    lvlm = result.timing["lvlm"]
    assert lvlm["requests"] == len(fake.questions) == result.queries["lvlm_requests"]
    assert lvlm["requests"] + lvlm["cache_hits"] == lvlm["objects"]  # every sighting: asked or cached
    assert lvlm["requests"] < lvlm["objects"] / 3  # the same instances are seen from many views
    # One question per object instance the graph holds: later sightings hit the cache.
    assert lvlm["requests"] == len(agent.graph.objects)
    asked = sorted(re.search(r"workspace of the (.+?)\?", q).group(1) for q in fake.questions)
    assert asked == sorted(node.name for node in agent.graph.objects.values())
    assert {key.split("(")[0] for key in result.graph} == {"countertop"}


def test_batched_mode_asks_once_per_frame_at_most(fake_vlm) -> None:
    fake, model = fake_vlm
    batched, _ = episode(model, "batched")
    assert batched.timing["lvlm"]["requests"] <= batched.queries["frames"]
    assert all(re.search(r"numbered red boxes", q) for q in fake.questions)
    fake.questions.clear()
    per_object, _ = episode(model, "per_object")
    assert batched.timing["lvlm"]["requests"] < per_object.timing["lvlm"]["requests"]


def test_missing_vlm_files_give_one_clear_error(tmp_path) -> None:
    with pytest.raises(UserError, match="--vlm-model PATH --mmproj PATH"):
        make_backend(make_run_config("local", "semantic", "oracle-boxes"))
    missing = str(tmp_path / "no.gguf")
    with pytest.raises(UserError, match="--vlm-model: lvlm model file .*no.gguf does not exist"):
        make_backend(make_run_config("local", "semantic", "oracle-boxes", vlm_model=missing, mmproj=missing))
