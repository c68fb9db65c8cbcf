"""The OpenAI backend against a scripted OpenAI-compatible server on loopback (no network, no key)."""

from __future__ import annotations

import base64
import io
import json
import logging
import random
import sys
import time

import numpy as np
import pytest
from fake_openai_server import FakeOpenAIServer, Scripted, error, reply
from hsgon_local.adapters.openai import client as backend
from hsgon_local.adapters.openai.client import (
    ChatClient,
    OpenAIBackendError,
    OpenAIClientConfig,
    OpenAIRanker,
    OpenAIWorkspaceLVLM,
    make_openai_backend_parts,
    strict_schema,
)
from PIL import Image

from hsgon_local.graph.nodes import ObjectNode, WorkspaceNode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.ranking import prompts
from hsgon_local.types import Detection, Intrinsics, Observation, Pose
from hsgon_local.types.interfaces import Ranker, RankerError, WorkspaceLVLM

pytest.importorskip("openai")

SECRET = "sk-test-SECRET-0123456789abcdef"


# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture
def server():
    with FakeOpenAIServer() as fake:
        yield fake


@pytest.fixture(autouse=True)
def api_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)


def make_config(server: FakeOpenAIServer, **overrides) -> OpenAIClientConfig:
    settings = {"base_url": server.base_url, "timeout_s": 2.0, "max_retries": 3, "backoff_s": 0.5}
    settings.update(overrides)
    return OpenAIClientConfig(**settings)


def make_ranker(config: OpenAIClientConfig, sleeps: list[float] | None = None, **kwargs) -> OpenAIRanker:
    sleep = sleeps.append if sleeps is not None else _no_sleep
    return OpenAIRanker(config, client=ChatClient(config, sleep=sleep), **kwargs)


def make_lvlm(config: OpenAIClientConfig, mode: str = "per_object", sleeps: list[float] | None = None):
    sleep = sleeps.append if sleeps is not None else _no_sleep
    return OpenAIWorkspaceLVLM(config, mode, client=ChatClient(config, sleep=sleep))


def _no_sleep(seconds: float) -> None:
    raise AssertionError(f"unexpected sleep({seconds})")


def make_graph() -> HierarchicalSceneGraph:
    """countertop(ws_0): bread, knife; table(ws_1): apple; shelf(ws_2): nothing."""
    graph = HierarchicalSceneGraph()
    layout = {
        "ws_0": ("countertop", (1.0, 0.9, 2.0), [("obj_0", "bread"), ("obj_1", "knife")]),
        "ws_1": ("table", (-1.0, 0.7, 0.5), [("obj_2", "apple")]),
        "ws_2": ("shelf", (0.0, 1.5, -2.0), []),
    }
    for ws_id, (name, position, objects) in layout.items():
        node = WorkspaceNode(ws_id, name, (0, 0, 10, 10), np.array([position]))
        graph.workspaces[ws_id] = node
        for obj_id, obj_name in objects:
            graph.objects[obj_id] = ObjectNode(obj_id, obj_name, (0, 0, 5, 5), np.array([position]), workspace_id=ws_id)
            node.object_ids.append(obj_id)
    return graph


def ranking_answer(*keys: str) -> str:
    return json.dumps({"ranking": list(keys)})


def make_observation() -> Observation:
    rng = np.random.default_rng(0)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 1] = rng.integers(40, 200, size=(48, 64))  # green noise: no pure red anywhere in the frame
    rgb[..., 2] = 90
    return Observation(rgb, np.ones((48, 64), np.float32), Pose(0.0, 0.0, 0.0), Intrinsics(64, 48))


def decode_image(content: list[dict]) -> np.ndarray:
    (part,) = [p for p in content if p["type"] == "image_url"]
    url = part["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    png = base64.b64decode(url.split(",", 1)[1])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def assert_only_box_drawn(image: np.ndarray, frame: np.ndarray, box: tuple[int, int, int, int]) -> None:
    """Every changed pixel is pure red and lies on the box's outline band; the outline is there."""
    assert image.shape == frame.shape
    changed = np.any(image != frame, axis=2)
    assert changed.any()
    assert np.all(image[changed] == (255, 0, 0))
    x1, y1, x2, y2 = box
    inside = np.zeros(changed.shape, bool)
    inside[y1:y2, x1:x2] = True
    assert not changed[~inside].any(), "pixels changed outside the box"
    width = max(2, round(min(frame.shape[:2]) / 150))
    interior = np.zeros(changed.shape, bool)
    interior[y1 + width : y2 - width, x1 + width : x2 - width] = True
    assert not changed[interior].any(), "pixels changed inside the box's interior"
    assert changed[y1, x1:x2].all() and changed[y2 - 1, x1:x2].all()  # top and bottom edges
    assert changed[y1:y2, x1].all() and changed[y1:y2, x2 - 1].all()  # left and right edges


# ---------------------------------------------------------------- the ranker: request and good answers


def test_ranker_sends_the_paper_prompt_and_parses_a_good_answer(server):
    graph = make_graph()
    server.script(reply(ranking_answer("table(ws_1)", "countertop(ws_0)"), prompt_tokens=120, completion_tokens=9))
    ranker = make_ranker(make_config(server))

    ranking = ranker.rank("apple", graph, visited=set())

    (request,) = server.requests
    assert request.path == "/v1/chat/completions"
    assert request.headers["authorization"] == f"Bearer {SECRET}"
    body = request.body
    assert body["model"] == "gpt-4o"
    assert body["temperature"] == 0
    paper_dict = {"countertop(ws_0)": ["bread(obj_0)", "knife(obj_1)"], "table(ws_1)": ["apple(obj_2)"], "shelf(ws_2)": []}
    assert graph.to_paper_dict() == paper_dict
    assert body["messages"] == [
        {"role": "system", "content": prompts.RANKING_SYSTEM},
        {"role": "user", "content": prompts.ranking_prompt("apple", paper_dict)},
    ]
    assert json.dumps(paper_dict) in body["messages"][1]["content"]
    fmt = body["response_format"]
    assert fmt["type"] == "json_schema" and fmt["json_schema"]["name"] == "ranking" and fmt["json_schema"]["strict"] is True
    schema = fmt["json_schema"]["schema"]
    assert schema["properties"]["ranking"]["items"]["enum"] == list(paper_dict)  # the empty shelf is a key too
    assert schema["additionalProperties"] is False and schema["required"] == ["ranking"]

    assert [c.node_id for c in ranking.candidates] == ["ws_1", "ws_0"]  # the unnamed shelf is not appended
    assert [c.name for c in ranking.candidates] == ["table", "countertop"]
    assert [c.score for c in ranking.candidates] == [1.0, 0.5]
    assert ranking.candidates[0].position == (-1.0, 0.7, 0.5)
    assert ranking.ranker == "llm" and ranking.fallback is None
    assert ranking.info["raw"] == ranking_answer("table(ws_1)", "countertop(ws_0)")
    assert ranking.info["structured"] is True and ranking.info["cached"] is False

    usage = ranker.pop_usage()
    assert usage["requests"] == 1 and usage["retries"] == 0 and usage["cache_hits"] == 0
    assert usage["prompt_tokens"] == 120 and usage["completion_tokens"] == 9
    assert ranker.pop_usage()["requests"] == 0  # popped


def test_ranker_skips_visited_workspaces(server):
    graph = make_graph()
    answer = ranking_answer("table(ws_1)", "shelf(ws_2)", "countertop(ws_0)")
    server.script(reply(answer), reply(ranking_answer("table(ws_1)")))
    ranker = make_ranker(make_config(server))

    ranking = ranker.rank("apple", graph, visited={"ws_1"})
    assert [c.node_id for c in ranking.candidates] == ["ws_2", "ws_0"]
    assert [c.score for c in ranking.candidates] == [1.0, 0.5]
    assert ranking.info["skipped_visited"] == ["ws_1"]
    assert "table(ws_1)" in server.bodies[0]["messages"][1]["content"]  # the whole graph is sent, as in the paper

    with pytest.raises(RankerError, match="only visited"):
        ranker.rank("apple", graph, visited={"ws_1"})


def test_ranker_with_everything_visited_sends_nothing(server):
    ranking = make_ranker(make_config(server)).rank("apple", make_graph(), visited={"ws_0", "ws_1", "ws_2"})
    assert ranking.candidates == [] and server.requests == []


def test_ranker_tolerant_parser_without_json_schema(server):
    server.script(reply('Sure. {"ranking": ["shelf(ws_2)", "countertop(ws_0)"'))  # truncated JSON, prose around it
    ranking = make_ranker(make_config(server), use_json_schema=False).rank("mug", make_graph(), set())
    assert "response_format" not in server.bodies[0]
    assert [c.node_id for c in ranking.candidates] == ["ws_2", "ws_0"]
    assert ranking.info["structured"] is False


# ---------------------------------------------------------------- the ranker: bad answers


@pytest.mark.parametrize(
    ("answer", "reason"),
    [
        ("I cannot help with that {{{", "names no known workspace"),  # malformed JSON, no key in it
        (ranking_answer("sofa(ws_9)"), "names no known workspace"),  # an unknown workspace id
        (ranking_answer(), "names no known workspace"),  # an empty list
        (None, "names no known workspace"),  # no content at all
    ],
)
def test_ranker_unusable_answer_raises_ranker_error(server, answer, reason):
    server.script(reply(answer))
    ranker = make_ranker(make_config(server))
    with pytest.raises(RankerError, match=reason):
        ranker.rank("apple", make_graph(), set())
    assert len(server.requests) == 1  # a bad answer is not retried (temperature 0 would repeat it)
    assert ranker.pop_usage()["parse_failures"] == 1


def test_ranker_answer_that_is_not_a_chat_completion_raises_ranker_error(server):
    server.script(Scripted(200, "<html>proxy error</html>"), reply(ranking_answer("countertop(ws_0)")))
    with pytest.raises(RankerError, match="not a chat completion"):
        make_ranker(make_config(server)).rank("apple", make_graph(), set())
    assert len(server.requests) == 1


def test_ranker_unknown_ids_are_dropped_from_an_otherwise_good_answer(server):
    server.script(reply(ranking_answer("sofa(ws_9)", "countertop(ws_0)", "bread(obj_0)")))
    ranking = make_ranker(make_config(server)).rank("apple", make_graph(), set())
    assert [c.node_id for c in ranking.candidates] == ["ws_0"]


# ---------------------------------------------------------------- faults: retries, timeouts, auth


def test_429_then_success_honours_retry_after(server, caplog):
    server.script(error(429, "rate limited", headers={"Retry-After": "2"}), reply(ranking_answer("countertop(ws_0)")))
    sleeps: list[float] = []
    ranker = make_ranker(make_config(server), sleeps)
    with caplog.at_level(logging.DEBUG, logger="hsgon_local.adapters.openai.client"):
        ranking = ranker.rank("bread", make_graph(), set())
    assert [c.node_id for c in ranking.candidates] == ["ws_0"]
    assert sleeps == [2.0]
    assert len(server.requests) == 2 and server.bodies[0] == server.bodies[1]
    usage = ranker.pop_usage()
    assert usage["requests"] == 2 and usage["retries"] == 1 and usage["wait_seconds"] == 2.0
    assert "429" in caplog.text and SECRET not in caplog.text


def test_500_until_retries_run_out_raises_ranker_error(server):
    server.script(error(500), error(502), error(503), reply(ranking_answer("countertop(ws_0)")))
    sleeps: list[float] = []
    ranker = make_ranker(make_config(server, max_retries=2, backoff_s=0.5, jitter_seed=7), sleeps)
    with pytest.raises(RankerError, match="HTTP 503 after 3 attempt") as caught:
        ranker.rank("bread", make_graph(), set())
    assert len(server.requests) == 3 and server.remaining == 1  # 1 + max_retries requests, then stop
    rng = random.Random(7)
    assert sleeps == [0.5 * (1 + 0.25 * rng.random()), 1.0 * (1 + 0.25 * rng.random())]  # exponential, seeded jitter
    assert 0.5 <= sleeps[0] <= 0.625 and 1.0 <= sleeps[1] <= 1.25
    usage = ranker.pop_usage()
    assert usage["requests"] == 3 and usage["retries"] == 2
    assert SECRET not in str(caught.value)


def test_a_hang_past_the_timeout_is_retried_then_fails(server):
    server.script(Scripted(delay=5.0), Scripted(delay=5.0))
    sleeps: list[float] = []
    ranker = make_ranker(make_config(server, timeout_s=0.5, max_retries=1), sleeps)
    start = time.monotonic()
    with pytest.raises(RankerError, match=r"did not answer within 0.5 s"):
        ranker.rank("bread", make_graph(), set())
    elapsed = time.monotonic() - start
    assert len(server.requests) == 2 and len(sleeps) == 1
    assert elapsed < 3.0
    usage = ranker.pop_usage()
    assert usage["requests"] == 2 and usage["retries"] == 1 and usage["request_seconds"] >= 0.9


def test_connection_refused_is_retried_then_fails():
    with FakeOpenAIServer() as fake:
        base_url = fake.base_url  # closed when the block ends: nothing listens there any more
    sleeps: list[float] = []
    config = OpenAIClientConfig(base_url=base_url, timeout_s=1.0, max_retries=2, backoff_s=0.1)
    ranker = make_ranker(config, sleeps)
    with pytest.raises(RankerError, match="could not connect"):
        ranker.rank("bread", make_graph(), set())
    assert len(sleeps) == 2 and ranker.pop_usage()["requests"] == 3


def test_401_is_a_clear_fatal_error_without_retry_or_key(server):
    # OpenAI's real 401 message quotes part of the key; this one quotes all of it to test the redaction
    server.script(error(401, f"Incorrect API key provided: {SECRET}. You can find your API key at ..."))
    ranker = make_ranker(make_config(server))
    with pytest.raises(OpenAIBackendError) as caught:
        ranker.rank("bread", make_graph(), set())
    message = str(caught.value)
    assert "OPENAI_API_KEY" in message and "401" in message
    assert SECRET not in message and "0123456789abcdef" not in message
    assert caught.value.status == 401 and caught.value.fatal
    assert caught.value.__cause__ is None and caught.value.__suppress_context__  # no chained SDK error to print
    assert not isinstance(caught.value, RankerError)  # a wrong key stops the run instead of falling back
    assert len(server.requests) == 1


@pytest.mark.parametrize(("status", "words"), [(400, "rejected the request"), (404, "unknown model 'gpt-4o'")])
def test_400_and_404_are_not_retried(server, status, words):
    server.script(error(status, "nope"), reply(ranking_answer("countertop(ws_0)")))
    with pytest.raises(OpenAIBackendError, match=words):
        make_ranker(make_config(server)).rank("bread", make_graph(), set())
    assert len(server.requests) == 1


def test_missing_key_is_a_clear_error_and_sends_nothing(server, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY")
    server.script(reply(ranking_answer("countertop(ws_0)")), reply("countertop"))
    with pytest.raises(OpenAIBackendError, match="OPENAI_API_KEY is not set: export OPENAI_API_KEY="):
        make_ranker(make_config(server)).rank("bread", make_graph(), set())
    with pytest.raises(OpenAIBackendError, match="OPENAI_API_KEY"):
        make_lvlm(make_config(server)).infer(make_observation(), [Detection("bread", (4, 4, 20, 20))])
    assert server.requests == []


def test_missing_openai_package_is_one_clear_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "openai", None)  # makes `import openai` raise ImportError
    with pytest.raises(OpenAIBackendError) as caught:
        ChatClient(OpenAIClientConfig())
    assert str(caught.value) == "the openai backend needs the openai package: pip install 'hsgon-local[openai]'"


def test_server_without_json_schema_gets_one_retry_without_it_and_it_is_remembered(server):
    server.script(
        error(400, "Unrecognized request argument supplied: response_format"),
        reply(ranking_answer("countertop(ws_0)")),
        reply(ranking_answer("table(ws_1)")),
    )
    ranker = make_ranker(make_config(server))
    assert ranker.rank("bread", make_graph(), set()).best.node_id == "ws_0"
    assert ranker.rank("apple", make_graph(), set()).best.node_id == "ws_1"
    bodies = server.bodies
    assert "response_format" in bodies[0]
    assert "response_format" not in bodies[1] and "response_format" not in bodies[2]
    assert ranker.client.structured_output is False
    assert ranker.pop_usage()["requests"] == 3


# ---------------------------------------------------------------- cache and accounting


def test_cache_hit_makes_no_request_and_holds_no_key(server, tmp_path, monkeypatch):
    cache_dir = tmp_path / "cache"
    config = make_config(server, cache_dir=cache_dir)
    server.script(reply(ranking_answer("table(ws_1)", "countertop(ws_0)"), prompt_tokens=50, completion_tokens=7))
    ranker = make_ranker(config)
    first = ranker.rank("apple", make_graph(), set())
    second = ranker.rank("apple", make_graph(), set())
    assert len(server.requests) == 1
    assert [c.node_id for c in second.candidates] == [c.node_id for c in first.candidates]
    assert second.info["cached"] is True and second.info["raw"] == first.info["raw"]
    usage = ranker.pop_usage()
    assert usage["requests"] == 1 and usage["cache_hits"] == 1 and usage["prompt_tokens"] == 50

    # a rerun (new client, even without a key) is free and identical
    monkeypatch.delenv("OPENAI_API_KEY")
    rerun = make_ranker(config).rank("apple", make_graph(), set())
    assert [c.node_id for c in rerun.candidates] == ["ws_1", "ws_0"] and len(server.requests) == 1

    files = [p for p in cache_dir.rglob("*") if p.is_file()]
    assert len(files) == 1 and files[0].suffix == ".json"  # no temp file left behind
    text = files[0].read_text()
    assert SECRET not in text and "Bearer" not in text
    entry = json.loads(text)
    assert entry["text"] == first.info["raw"] and entry["usage"] == {"prompt_tokens": 50, "completion_tokens": 7}
    assert files[0].stem == entry["key"] and len(entry["key"]) == 64

    # a different request (another target) misses the cache
    server.script(reply(ranking_answer("shelf(ws_2)")))
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    assert make_ranker(config).rank("mug", make_graph(), set()).best.node_id == "ws_2"
    assert len(server.requests) == 2


def test_cache_key_covers_the_whole_request():
    request = {"model": "gpt-4o", "messages": [{"role": "user", "content": "a"}], "temperature": 0.0}
    key = backend.ResponseCache.key(request)
    assert key == backend.ResponseCache.key(dict(reversed(list(request.items()))))  # canonical: key order is irrelevant
    assert key != backend.ResponseCache.key({**request, "temperature": 0.5})
    assert key != backend.ResponseCache.key({**request, "response_format": {"type": "json_object"}})
    assert key != backend.ResponseCache.key({**request, "messages": [{"role": "user", "content": "b"}]})


# ---------------------------------------------------------------- the workspace LVLM


def test_lvlm_per_object_sends_one_box_per_query(server):
    observation = make_observation()
    detections = [Detection("bread", (5, 6, 25, 30)), Detection("knife", (30, 10, 60, 40))]
    server.script(reply("The Countertop.", prompt_tokens=300, completion_tokens=4), reply("", completion_tokens=0))
    lvlm = make_lvlm(make_config(server))

    answers = lvlm.infer(observation, detections)

    assert answers == {0: "countertop"}  # the empty answer leaves the knife out
    assert len(server.requests) == 2
    for body, detection in zip(server.bodies, detections, strict=True):
        assert body["model"] == "gpt-4o" and body["temperature"] == 0 and "response_format" not in body
        (message,) = body["messages"]
        assert message["role"] == "user"
        texts = [p["text"] for p in message["content"] if p["type"] == "text"]
        assert texts == [prompts.workspace_question(detection.label)]
        assert_only_box_drawn(decode_image(message["content"]), observation.rgb, detection.box)
    usage = lvlm.pop_usage()
    assert usage["requests"] == 2 and usage["parse_failures"] == 1
    assert usage["prompt_tokens"] == 311 and usage["completion_tokens"] == 4


def test_lvlm_batched_sends_one_query_with_numbered_boxes(server):
    observation = make_observation()
    detections = [Detection("bread", (5, 6, 25, 30)), Detection("knife", (30, 10, 60, 40)), Detection("cup", (2, 2, 8, 8))]
    server.script(reply('{"1": "the counter top", "2": "sink", "3": "???"}'))
    lvlm = make_lvlm(make_config(server), mode="batched")

    assert lvlm.infer(observation, detections) == {0: "counter top", 1: "sink"}

    (body,) = server.bodies
    content = body["messages"][0]["content"]
    texts = [p["text"] for p in content if p["type"] == "text"]
    assert texts == [prompts.batched_workspace_question(["bread", "knife", "cup"])]
    image = decode_image(content)
    changed = np.any(image != observation.rgb, axis=2)
    for x1, y1, x2, y2 in (d.box for d in detections):
        assert changed[y1, x1:x2].all() and changed[y2 - 1, x1:x2].all()  # every box is drawn
    schema = body["response_format"]["json_schema"]["schema"]
    assert schema["required"] == ["1", "2", "3"] and schema["additionalProperties"] is False
    assert "maxLength" not in json.dumps(schema)  # strict mode rejects string lengths
    assert lvlm.pop_usage()["parse_failures"] == 1


def test_lvlm_batched_unparseable_answer_leaves_all_out(server):
    server.script(reply("countertop, sink"))
    lvlm = make_lvlm(make_config(server), mode="batched")
    assert lvlm.infer(make_observation(), [Detection("bread", (5, 6, 25, 30)), Detection("cup", (2, 2, 8, 8))]) == {}
    assert lvlm.pop_usage()["parse_failures"] == 2


def test_lvlm_without_detections_sends_nothing(server):
    assert make_lvlm(make_config(server)).infer(make_observation(), []) == {}
    assert server.requests == []


def test_lvlm_server_error_after_retries_raises(server):
    server.script(error(503), error(503))
    sleeps: list[float] = []
    with pytest.raises(OpenAIBackendError, match="HTTP 503"):
        make_lvlm(make_config(server, max_retries=1), sleeps=sleeps).infer(
            make_observation(), [Detection("bread", (5, 6, 25, 30))]
        )
    assert len(server.requests) == 2 and len(sleeps) == 1


# ---------------------------------------------------------------- wiring and helpers


def test_make_openai_backend_parts(server):
    parts = make_openai_backend_parts(make_config(server))
    assert set(parts) == {"lvlm", "ranker"}
    assert isinstance(parts["lvlm"], WorkspaceLVLM) and isinstance(parts["ranker"], Ranker)
    assert parts["lvlm"].client is not parts["ranker"].client  # separate usage per adapter
    assert SECRET not in repr(parts["lvlm"].client) and SECRET not in repr(parts["lvlm"].config)


def test_strict_schema_adapts_the_shared_schemas():
    schema = strict_schema(prompts.batched_workspace_schema(2))
    assert schema["additionalProperties"] is False and schema["required"] == ["1", "2"]
    assert schema["properties"]["1"] == {"type": "string"}
    assert "maxLength" in prompts.batched_workspace_schema(2)["properties"]["1"]  # the original is untouched


def test_retry_after_parsing():
    assert backend._retry_after({"retry-after": "2"}) == 2.0
    assert backend._retry_after({"retry-after-ms": "1500"}) == 1.5
    assert backend._retry_after({}) is None
    assert backend._retry_after({"retry-after": "soon"}) is None
