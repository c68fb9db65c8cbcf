"""A whole offline episode on the openai backend, against a fake OpenAI-compatible server on loopback.

GPT-4o names the workspaces of the simulator's boxes (``--perception oracle-boxes``) and ranks them
(``--ranker llm``); the episode result records the request counts and token usage.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace

import pytest
from fake_openai_server import FakeOpenAIServer, Scripted, completion_body

from hsgon_local.agent.assembly import make_backend
from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import make_run_config
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.world.scenes import load_scenes

pytest.importorskip("openai")


def answer(body: dict) -> Scripted:
    """An LVLM question gets "countertop" (or "dining table" for table things); a ranking gets the keys reversed."""
    user = body["messages"][-1]["content"]
    if isinstance(user, list):  # an image and a question: the workspace LVLM
        question = next(part["text"] for part in user if part["type"] == "text")
        label = re.search(r"workspace of the (.+?)\?", question).group(1)
        text = "dining table" if label in {"apple", "bowl", "fork"} else "The countertop."
        return Scripted(200, completion_body(text, prompt_tokens=400, completion_tokens=2))
    graph = json.loads(re.search(r"Scene graph: (\{.*\})\n", user).group(1))
    return Scripted(200, completion_body(json.dumps({"ranking": list(graph)[::-1]}), 150, 12))


@pytest.fixture()
def server(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-episode")
    with FakeOpenAIServer() as fake:
        fake.responder = answer
        yield fake


def test_a_whole_episode_records_requests_and_tokens(server) -> None:
    scenes = load_scenes(None)
    backend = make_backend(make_run_config("openai", "llm", "oracle-boxes", base_url=server.base_url))
    assert backend.describe()["lvlm"] == "openai-lvlm (gpt-4o)" and backend.describe()["ranker"] == "llm (gpt-4o)"
    agent = HSGONAgent(backend.perception, backend.ranker)
    result = run_episode(OfflineEnvironment(scenes), agent, EpisodeSpec("DemoKitchen", "Bread"), SETTINGS["unconstrained"])

    bodies = server.bodies
    lvlm = [b for b in bodies if isinstance(b["messages"][-1]["content"], list)]
    ranking = [b for b in bodies if not isinstance(b["messages"][-1]["content"], list)]
    assert lvlm and ranking and len(lvlm) + len(ranking) == len(bodies)
    assert all(b["model"] == "gpt-4o" and b["temperature"] == 0 for b in bodies)
    queries = result.queries
    # per-object mode through the shared instance cache: one request per object instance, not per sighting
    assert queries["lvlm_requests"] == len(lvlm) < queries["lvlm_objects"]
    assert queries["lvlm_requests"] + queries["lvlm_cache_hits"] == queries["lvlm_objects"]
    assert queries["llm_requests"] == len(ranking)
    assert queries["lvlm_prompt_tokens"] == 400 * len(lvlm) and queries["lvlm_completion_tokens"] == 2 * len(lvlm)
    assert queries["llm_prompt_tokens"] == 150 * len(ranking) and queries["llm_completion_tokens"] == 12 * len(ranking)
    assert result.fallbacks == 0
    # The workspaces GPT-4o named are the graph's; the ranked order came from the server.
    assert {key.split("(")[0] for key in result.graph} <= {"countertop", "dining table"}
    first_graph = json.loads(re.search(r"Scene graph: (\{.*\})\n", ranking[0]["messages"][-1]["content"]).group(1))
    assert result.steps[0]["goal"]["id"] == re.search(r"\((ws_\d+)\)", list(first_graph)[-1]).group(1)
    assert "sk-test-episode" not in json.dumps(result.to_json())


def test_a_broken_ranker_answer_falls_back_and_is_recorded(server) -> None:
    def broken(body: dict) -> Scripted:
        if isinstance(body["messages"][-1]["content"], list):
            return answer(body)
        return Scripted(200, completion_body("I think the bread is probably somewhere nice."))

    server.responder = broken
    config = make_run_config("openai", "llm", "oracle-boxes", base_url=server.base_url)
    backend = make_backend(replace(config, on_model_failure="fallback"))
    agent = HSGONAgent(backend.perception, backend.ranker)
    result = run_episode(OfflineEnvironment(load_scenes(None)), agent, EpisodeSpec("DemoKitchen", "Bread"),
                         SETTINGS["unconstrained"])
    assert result.fallbacks >= 1
    assert all("semantic" in step["fallback"] for step in result.steps if step["kind"] == "workspace")
