"""``hsgon serve``: a whole episode over HTTP answers what the library answers, and every bad request gets its
documented status and a JSON error naming the field, after which the server still serves.

The server runs in this process on 127.0.0.1 (port 0: a free one) under uvicorn, with the flat-colour
perception of ``examples/flat_colour_perception.py`` (the frames' own colours: nothing a robot could not send),
so decisions go to real workspaces. Every request loop is bounded in count and time and stops by itself.
"""

from __future__ import annotations

import http.client
import json
import select
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))

import flat_colour_perception as fcp  # noqa: E402
import record_sequence  # noqa: E402

from hsgon_local.evaluation.runs import make_environment  # noqa: E402
from hsgon_local.robot import RobotAction, RobotAgent, depth_to_mm, encode_png  # noqa: E402
from hsgon_local.robot.serve import (  # noqa: E402
    DEFAULT_REQUEST_TIMEOUT_S,
    EpisodeStore,
    ServeError,
    ServeOptions,
    check_options,
    check_servable,
    http_stack,
    make_server,
)
from hsgon_local.types.errors import MissingDependencyError  # noqa: E402
from tests.conftest import skip_or_fail  # noqa: E402

SCENE = "FloorPlan1"
TOKEN = "t0ken-for-the-tests-0123456789"
MAX_BODY = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def stack() -> Any:
    try:
        return http_stack()
    except MissingDependencyError as exc:
        skip_or_fail(f"the serve extra is not installed ({exc})")


@pytest.fixture(scope="module")
def config():
    return fcp.flat_colour_config(SCENE)


class Running:
    """A server serving in a thread, stopped by ``stop`` (bounded join)."""

    def __init__(self, server: Any) -> None:
        self.server = server
        self.thread = threading.Thread(target=server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.thread.join(15)
        self.server.server_close()


def _start(config, **options: Any) -> Running:
    return Running(make_server(config, ServeOptions(port=0, **{"max_body_bytes": MAX_BODY, **options})))


@pytest.fixture(scope="module")
def server(stack, config) -> Iterator[Any]:
    running = _start(config, max_episodes=3)
    yield running.server
    running.stop()


@pytest.fixture(scope="module")
def token_server(stack, config) -> Iterator[Any]:
    running = _start(config, token=TOKEN)
    yield running.server
    running.stop()


@pytest.fixture()
def env(config):
    environment = make_environment(config.environment)
    environment.reset(SCENE)
    return environment


class Client:
    def __init__(self, server: Any, token: str | None = None) -> None:
        self.host, self.port = server.server_address[:2]
        self.token = token

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None) -> tuple[int, Any]:
        connection = http.client.HTTPConnection(self.host, self.port, timeout=60)
        all_headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        all_headers.update(headers or {})
        try:
            connection.request(method, path, body=body, headers=all_headers)
            response = connection.getresponse()
            assert response.getheader("Content-Type") == "application/json", (method, path)
            data = response.read()
            return response.status, json.loads(data) if data else None
        finally:
            connection.close()

    def json(self, method: str, path: str, payload: Any) -> tuple[int, Any]:
        return self.request(method, path, json.dumps(payload).encode(), {"Content-Type": "application/json"})

    def observe(self, episode: str, parts: dict[str, bytes] | list[tuple[str, bytes]]) -> tuple[int, Any]:
        body, content_type = multipart(parts)
        return self.request("POST", f"/episodes/{episode}/observations", body, {"Content-Type": content_type})

    def health(self) -> dict:
        status, body = self.request("GET", "/health")
        assert status == 200 and body["status"] == "ok"
        return body


def multipart(parts: dict[str, bytes] | list[tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    chunks = []
    for name, data in (parts.items() if isinstance(parts, dict) else parts):
        kind = "application/json" if name == "meta" else "image/png"
        chunks.append(f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n"
                      f"Content-Type: {kind}\r\n\r\n".encode() + data + b"\r\n")
    return b"".join(chunks) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def frame_parts(rgb: np.ndarray, depth_mm: np.ndarray, pose: Any, intrinsics: Any, **meta: Any) -> dict[str, bytes]:
    camera = {"width": intrinsics.width, "height": intrinsics.height, "vfov_deg": intrinsics.vfov_deg}
    info = {"pose": pose.to_dict(), "intrinsics": camera, **meta}
    return {"rgb": encode_png(rgb), "depth": encode_png(depth_mm), "meta": json.dumps(info).encode()}


def http_actor(client: Client, episode: str) -> Any:
    def act(rgb: np.ndarray, depth_mm: np.ndarray, pose: Any, intrinsics: Any) -> RobotAction:
        status, body = client.observe(episode, frame_parts(rgb, depth_mm, pose, intrinsics))
        assert status == 200, body
        body.pop("frame")
        if body["action"] == "rotate":
            return RobotAction("rotate", degrees=body["degrees"])
        return RobotAction("navigate_to", point=tuple(body["point"]), look_at=tuple(body["look_at"]), goal=body["goal"],
                           node_id=body["node_id"], node_name=body["node_name"])
    return act


def start_episode(client: Client, env: Any, **extra: Any) -> str:
    payload = {"target": "bread", "setting": "constrained", "seed": 3, "free_space": env.grid.points.tolist(),
               "grid_size": env.grid.grid_size, **extra}
    status, body = client.json("POST", "/episodes", payload)
    assert status == 201, body
    return body["id"]


def test_a_whole_episode_over_http_gives_the_librarys_actions(server, config, env) -> None:
    robot = RobotAgent(config)
    robot.reset("bread", env.grid.points.tolist(), "constrained", 3, env.grid.grid_size)
    expected = [e["action"] for e in record_sequence.drive(env, robot.act, max_moves=3, max_step_metres=1.2)]
    client = Client(server)
    env.reset(SCENE)
    episode = start_episode(client, env)
    got = [e["action"] for e in record_sequence.drive(env, http_actor(client, episode), 3, 1.2)]
    assert got == expected
    assert sum(a["action"] == "navigate_to" and a["goal"] == "workspace" for a in got) >= 1
    status, graph = client.request("GET", f"/episodes/{episode}/graph")
    assert status == 200 and graph == robot.graph()
    status, timings = client.request("GET", f"/episodes/{episode}/timings")
    assert status == 200 and timings["frames"] == len(got) and set(timings["stages"]) == set(robot.timings()["stages"])
    assert client.request("DELETE", f"/episodes/{episode}")[0] == 200
    assert client.request("GET", f"/episodes/{episode}/graph")[0] == 404


def test_two_episodes_at_once_keep_their_own_state(server, config, env) -> None:
    """Frames interleaved between two episodes give each the actions it gets alone."""
    client = Client(server)
    alone = []
    for target in ("bread", "apple"):
        env.reset(SCENE)
        episode = start_episode(client, env, target=target)
        alone.append([e["action"] for e in record_sequence.drive(env, http_actor(client, episode), 1, 1.2)])
        client.request("DELETE", f"/episodes/{episode}")
    env.reset(SCENE)
    first, second = start_episode(client, env, target="bread"), start_episode(client, env, target="apple")
    frames = record_sequence.drive(env, http_actor(client, first), 1, 1.2)  # the same frames for both
    together: dict[str, list] = {}

    def feed(episode: str) -> None:
        for entry in frames:
            status, body = client.observe(episode, frame_parts(entry["rgb"], entry["depth_mm"], entry["pose"],
                                                               entry["intrinsics"]))
            body.pop("frame", None)
            results[episode].append((status, body))

    client.request("DELETE", f"/episodes/{first}")  # it saw the frames once already: a fresh bread episode
    first = start_episode(client, env, target="bread")
    results: dict[str, list] = {first: [], second: []}
    threads = [threading.Thread(target=feed, args=(e,)) for e in (first, second)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    for episode, log in results.items():
        assert all(status == 200 for status, _ in log)
        together[episode] = [body for _, body in log]
    assert together[first] == alone[0][:len(frames)]
    # the apple episode saw the bread episode's frames: compare with the library on those frames
    robot = RobotAgent(config)
    robot.reset("apple", env.grid.points.tolist(), "constrained", 3, env.grid.grid_size)
    assert together[second] == [robot.act(e["rgb"], e["depth_mm"], e["pose"], e["intrinsics"]).to_json() for e in frames]
    for episode in (first, second):
        client.request("DELETE", f"/episodes/{episode}")


def _good_parts(env: Any, **meta: Any) -> dict[str, bytes]:
    observation = env.observe()
    return frame_parts(observation.rgb, depth_to_mm(observation.depth), observation.pose, observation.intrinsics,
                       **meta)


def png_header(width: int, height: int) -> bytes:
    """A PNG that declares ``width`` x ``height`` RGB pixels and holds none (what a decompression bomb declares)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


DEEP = b"[" * 100_000 + b"]" * 100_000


def _bad_requests(env: Any) -> list[tuple[str, Any, int, str | None]]:
    """(what, how to send it, status, field named)."""
    good = _good_parts(env)
    observation = env.observe()
    small = frame_parts(observation.rgb, depth_to_mm(observation.depth)[:100, :100], observation.pose,
                        observation.intrinsics)
    meta = json.loads(good["meta"])

    def with_meta(**fields: Any) -> dict[str, bytes]:
        return {**good, "meta": json.dumps({**meta, **fields}).encode()}

    def post(payload: Any) -> Any:
        return lambda c, e: c.json("POST", "/episodes", payload)

    return [
        # POST /episodes: the schema refuses before any slot is held
        ("malformed JSON", lambda c, e: c.request("POST", "/episodes", b"{target: bread", {}), 400, "body"),
        ("100,000-deep JSON", lambda c, e: c.request("POST", "/episodes", DEEP, {}), 400, "body"),
        ("JSON not an object", post(["bread"]), 422, "body"),
        ("empty body", lambda c, e: c.request("POST", "/episodes", b"", {"Content-Length": "0"}), 400, "body"),
        ("missing target", post({"seed": 1}), 422, "target"),
        ("target a number", post({"target": 5}), 422, "target"),
        ("empty target", post({"target": "", "free_space": [[0, 0]]}), 422, "target"),
        ("blank target", post({"target": "   "}), 422, "target"),
        ("unknown field", post({"target": "x", "speed": 1}), 422, "speed"),
        ("seed as text", post({"target": "x", "seed": "3"}), 422, "seed"),
        ("seed negative", post({"target": "x", "seed": -1}), 422, "seed"),
        ("seed a float", post({"target": "x", "seed": 3.0}), 422, "seed"),
        ("unknown setting", post({"target": "x", "setting": "bogus"}), 422, "setting"),
        ("grid size 0", post({"target": "x", "grid_size": 0}), 422, "grid_size"),
        ("free space as strings", post({"target": "x", "free_space": [["1", "2"]]}), 422, "free_space.0.0"),
        ("free space of triples", post({"target": "x", "free_space": [[1, 2, 3]]}), 422, "free_space.0"),
        ("free space far off", post({"target": "x", "free_space": [[0, 1e7]]}), 422, "free_space.0.1"),
        ("NaN in free space", lambda c, e: c.request("POST", "/episodes", b'{"target": "x", "free_space": [[NaN, 0]]}'),
         422, "free_space.0.0"),
        ("JSON as text/plain", lambda c, e: c.request("POST", "/episodes", b'{"target": "x"}',
                                                      {"Content-Type": "text/plain"}), 415, "Content-Type"),
        # observations: parts, images and meta
        ("wrong-size depth", lambda c, e: c.observe(e, small), 400, "depth"),
        ("depth as 8-bit", lambda c, e: c.observe(e, {**good, "depth": encode_png(observation.rgb)}), 400, "depth"),
        ("depth beyond 20 m", lambda c, e: c.observe(e, {**good, "depth": encode_png(np.full(
            observation.depth.shape, 20001, np.uint16))}), 400, "depth"),
        ("rgb not a PNG", lambda c, e: c.observe(e, {**good, "rgb": b"\x89PNG garbage"}), 400, "rgb"),
        ("rgb declaring 20000x20000", lambda c, e: c.observe(e, {**good, "rgb": png_header(20000, 20000)}), 400, "rgb"),
        ("rgb declaring 10000x10000", lambda c, e: c.observe(e, {**good, "rgb": png_header(10000, 10000)}), 400, "rgb"),
        ("missing depth part", lambda c, e: c.observe(e, {"rgb": good["rgb"], "meta": good["meta"]}), 400, "depth"),
        ("unknown part", lambda c, e: c.observe(e, {**good, "lidar": b"x"}), 400, "lidar"),
        ("rgb part twice", lambda c, e: c.observe(e, [("rgb", good["rgb"]), *good.items()]), 400, "rgb"),
        ("meta not JSON", lambda c, e: c.observe(e, {**good, "meta": b"pose=1"}), 400, "meta"),
        ("100,000-deep meta", lambda c, e: c.observe(e, {**good, "meta": DEEP}), 400, "meta"),
        ("meta not an object", lambda c, e: c.observe(e, {**good, "meta": b"[1]"}), 422, "meta"),
        ("missing pose", lambda c, e: c.observe(e, {**good, "meta": json.dumps(
            {"intrinsics": meta["intrinsics"]}).encode()}), 422, "meta.pose"),
        ("pose without y", lambda c, e: c.observe(e, with_meta(pose={"x": 0, "z": 0})), 422, "meta.pose.y"),
        ("pose.x as text", lambda c, e: c.observe(e, with_meta(pose={**meta["pose"], "x": "1"})), 422, "meta.pose.x"),
        ("horizon out of range", lambda c, e: c.observe(e, with_meta(pose={**meta["pose"], "horizon": 200})),
         400, "pose.horizon"),
        ("width a float", lambda c, e: c.observe(e, with_meta(intrinsics={**meta["intrinsics"], "width": 224.0})),
         422, "meta.intrinsics.width"),
        ("unknown meta field", lambda c, e: c.observe(e, with_meta(speed=1)), 422, "meta.speed"),
        ("meta free space as strings", lambda c, e: c.observe(e, with_meta(free_space=[["0", "0"]])), 422,
         "meta.free_space.0.0"),
        ("blocked as text", lambda c, e: c.observe(e, with_meta(blocked="yes")), 422, "meta.blocked"),
        ("not multipart", lambda c, e: c.request("POST", f"/episodes/{e}/observations", b"{}",
                                                 {"Content-Type": "application/json"}), 415, "Content-Type"),
        ("multipart without boundary", lambda c, e: c.request("POST", f"/episodes/{e}/observations", b"--x--\r\n",
                                                              {"Content-Type": "multipart/form-data"}), 400, "body"),
        # paths, methods, framing
        ("unknown episode", lambda c, e: c.request("GET", f"/episodes/{'0' * 32}/graph"), 404, "id"),
        ("unknown path", lambda c, e: c.request("GET", "/admin"), 404, "path"),
        ("trailing slash", lambda c, e: c.request("GET", "/health/"), 404, "path"),
        ("wrong method", lambda c, e: c.request("GET", "/episodes"), 405, "method"),
        ("PATCH", lambda c, e: c.request("PATCH", "/health"), 405, "method"),
        ("OPTIONS", lambda c, e: c.request("OPTIONS", "/episodes"), 405, "method"),
        ("PUT on an episode", lambda c, e: c.request("PUT", f"/episodes/{e}", b"{}"), 405, "method"),
        ("an unknown method", lambda c, e: c.request("BREW", "/health"), 405, "method"),
        ("no Content-Length", lambda c, e: raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\n\r\n"), 411, "Content-Length"),
        ("chunked body", lambda c, e: raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
                                              b"2\r\n{}\r\n0\r\n\r\n"), 411, "Content-Length"),
        ("body cut short", lambda c, e: raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Length: 50\r\n\r\n{}"),
         408, "Content-Length"),
        ("150 headers", lambda c, e: raw(c, b"GET /health HTTP/1.1\r\nHost: x\r\n" + b"".join(
            b"X-%d: y\r\n" % i for i in range(150)) + b"\r\n"), 431, "headers"),
        ("HTTP/9.9", lambda c, e: raw(c, b"GET /health HTTP/9.9\r\nHost: x\r\n\r\n"), 505, None),
        # what h11 can't parse: answered by our protocol before any application code, JSON all the same
        ("a broken request line", lambda c, e: raw(c, b"GARBAGE\r\n\r\n"), 400, None),
        ("two Content-Lengths", lambda c, e: raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n"
                                                    b"Content-Length: 6\r\n\r\n{}"), 400, None),
        ("a head over 16 KiB", lambda c, e: raw(c, b"GET /health HTTP/1.1\r\nHost: x\r\n" + b"X-Big: y\r\n" * 2000,
                                                 finish=False), 431, None),
    ]


def raw(client: Client, data: bytes, finish: bool = True) -> tuple[int, Any]:
    """Bytes as sent, the (status, JSON body) answered; ``finish``: half-close after sending."""
    with socket.create_connection((client.host, client.port), timeout=60) as sock:
        sock.sendall(data)
        if finish:
            sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in head.lower(), head
    return int(head.split()[1]), json.loads(body)


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # 10000 x 10000: refused all the same
def test_bad_requests_get_the_documented_answer_and_the_server_keeps_serving(server, env) -> None:
    client = Client(server)
    episode = start_episode(client, env)
    for what, send, status, field in _bad_requests(env):
        got_status, body = send(client, episode)
        assert (got_status, body.get("field")) == (status, field), (what, body)
        assert isinstance(body["error"], str) and 0 < len(body["error"]) < 1000, what
        assert "Traceback" not in body["error"]
        assert client.health()["episodes"] == 1, what  # nothing refused held a slot
    # the episode was not disturbed by the refused frames: it still answers its first action
    status, body = client.observe(episode, _good_parts(env))
    assert status == 200 and body["frame"] == 1 and body["action"] == "rotate"
    client.request("DELETE", f"/episodes/{episode}")


def test_a_long_request_line_is_refused_as_json(server) -> None:
    """Whether the application (414) or h11 (431: the head arrived in pieces over 16 KiB) sees it first."""
    status, body = raw(Client(server), b"GET /" + b"a" * 70_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
    assert status in (414, 431) and body["error"]


def test_head_is_answered_by_the_application_without_a_body(server) -> None:
    for path, status in (("/health", 405), ("/admin", 404), ("/openapi.json", 200)):
        connection = http.client.HTTPConnection(*server.server_address[:2], timeout=30)
        connection.request("HEAD", path)
        response = connection.getresponse()
        assert response.status == status and response.getheader("Content-Type") == "application/json", path
        assert response.read() == b""
        connection.close()


def test_a_huge_body_is_refused_before_it_is_read(server) -> None:
    client = Client(server)
    head = (f"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {50 * MAX_BODY}\r\n\r\n").encode()
    with socket.create_connection((client.host, client.port), timeout=30) as sock:
        sock.sendall(head + b"{")  # the rest (100 MiB) is never sent: the answer must come without it
        reply = b""
        while chunk := sock.recv(65536):  # the server closes the connection after its answer
            reply += chunk
    head_line, _, body = reply.partition(b"\r\n\r\n")
    assert head_line.split()[1] == b"413"
    assert json.loads(body)["field"] == "Content-Length"
    assert client.health()["status"] == "ok"


def test_a_client_that_sends_its_whole_body_first_still_reads_the_refusal(server, token_server) -> None:
    """A refusal sent before the body is read (413, 401) lingers: the body is read and dropped, no reset."""
    oversized = b'{"target": "' + b"x" * (2 * MAX_BODY) + b'"}'
    status, body = Client(server).request("POST", "/episodes", oversized)  # http.client sends it all, then reads
    assert (status, body["field"]) == (413, "Content-Length")
    status, body = Client(token_server).request("POST", "/episodes", b'{"target": "' + b"x" * MAX_BODY + b'"}')
    assert (status, body["field"]) == (401, "Authorization")


def test_the_episode_cap(server, env) -> None:
    client = Client(server)
    opened = [start_episode(client, env) for _ in range(server.episodes.cap - len(server.episodes))]
    status, body = client.json("POST", "/episodes", {"target": "bread"})
    assert status == 429 and "DELETE" in body["error"]
    for episode in opened:
        assert client.request("DELETE", f"/episodes/{episode}")[0] == 200
    assert client.health()["episodes"] == 0
    episode = start_episode(client, env)
    client.request("DELETE", f"/episodes/{episode}")


def test_free_space_may_come_with_the_first_frame_or_never(server, env) -> None:
    client = Client(server)
    status, body = client.json("POST", "/episodes", {"target": "bread", "seed": 3})
    episode = body["id"]
    parts = _good_parts(env, free_space=env.grid.points.tolist(), grid_size=env.grid.grid_size)
    status, body = client.observe(episode, parts)
    assert status == 200 and body["action"] == "rotate"
    assert server.episodes.get(episode).robot.agent.map_mode == "given"
    client.request("DELETE", f"/episodes/{episode}")
    status, body = client.json("POST", "/episodes", {"target": "bread", "seed": 3})
    episode = body["id"]  # no free_space anywhere: the agent maps the floor from depth
    answers = [client.observe(episode, _good_parts(env)) for _ in range(12)]
    assert all(status == 200 for status, _ in answers)
    assert server.episodes.get(episode).robot.agent.map_mode == "observed"
    last = answers[-1][1]
    assert last["action"] == "navigate_to" and last["path"][0] == [env.pose.x, env.pose.z]
    deep = {**_good_parts(env, blocked=True), "depth": encode_png(np.full(env.observe().depth.shape, 30000, np.uint16))}
    status, body = client.observe(episode, deep)  # a refused frame changes nothing: the blocked report is not used up
    assert (status, body["field"]) == (400, "depth") and "beyond 20000 mm" in body["error"], body
    status, body = client.observe(episode, _good_parts(env, blocked=True))  # it never moved: the move is blocked
    assert status == 200 and body["action"] == "navigate_to" and body["point"] != last["point"]
    client.request("DELETE", f"/episodes/{episode}")


def test_meta_free_space_and_blocked_reach_the_agent(server, env) -> None:
    """``free_space`` in a later frame goes to ``update_free_space`` (with ``grid_size``); ``blocked`` reaches
    ``report_blocked`` where the agent has it, and is refused naming the field where it does not."""
    client = Client(server)
    episode = start_episode(client, env)
    assert client.observe(episode, _good_parts(env, blocked=False))[0] == 200
    robot = server.episodes.get(episode).robot
    calls: list[tuple[list, Any]] = []
    update = robot.update_free_space
    robot.update_free_space = lambda points, grid_size=None: (calls.append((points, grid_size)),
                                                              update(points, grid_size))[1]
    points = env.grid.points.tolist()
    status, body = client.observe(episode, _good_parts(env, free_space=points, grid_size=env.grid.grid_size))
    assert status == 200 and body["frame"] == 2, body
    assert calls == [(points, env.grid.grid_size)]
    status, body = client.observe(episode, _good_parts(env, blocked=True))
    assert (status, body["field"]) == (400, "blocked") and "not a navigate_to" in body["error"]  # it answered rotate
    client.request("DELETE", f"/episodes/{episode}")


def test_the_openapi_schema_describes_every_route_and_resolves(server) -> None:
    status, schema = Client(server).request("GET", "/openapi.json")
    assert status == 200 and schema["openapi"].startswith("3.")
    assert set(schema["paths"]) == {"/health", "/episodes", "/episodes/{episode_id}/observations",
                                    "/episodes/{episode_id}/graph", "/episodes/{episode_id}/timings",
                                    "/episodes/{episode_id}"}
    components = schema["components"]["schemas"]
    start = components["EpisodeStart"]
    assert start["required"] == ["target"] and start["additionalProperties"] is False
    assert set(components["ObservationMeta"]["properties"]) == {"pose", "intrinsics", "free_space", "grid_size",
                                                                "blocked"}
    body = schema["paths"]["/episodes/{episode_id}/observations"]["post"]["requestBody"]["content"]
    assert set(body["multipart/form-data"]["schema"]["required"]) == {"rgb", "depth", "meta"}
    refs = set()

    def collect(node: Any) -> None:
        if isinstance(node, dict):
            refs.update(v for k, v in node.items() if k == "$ref")
            for value in node.values():
                collect(value)
        elif isinstance(node, list):
            for value in node:
                collect(value)

    collect(schema)
    assert refs and all(ref.removeprefix("#/components/schemas/") in components for ref in refs), refs


@pytest.mark.parametrize("header", [None, "Bearer wrong-token-0123456789", f"Basic {TOKEN}", f"Bearer {TOKEN}x"])
def test_a_wrong_or_missing_token_gets_401(token_server, header: str | None) -> None:
    client = Client(token_server)
    headers = {"Authorization": header} if header else {}
    for method, path, body in (("GET", "/health", None), ("POST", "/episodes", b'{"target": "bread"}'),
                               ("GET", f"/episodes/{'a' * 32}/graph", None), ("GET", "/openapi.json", None),
                               ("PATCH", "/health", None), ("OPTIONS", "/episodes", None), ("BREW", "/health", None),
                               ("GET", "/admin", None)):
        status, answer = client.request(method, path, body, headers)
        assert (status, answer["field"]) == (401, "Authorization"), (method, path)
    connection = http.client.HTTPConnection(*token_server.server_address[:2], timeout=30)
    connection.request("HEAD", "/health", headers=headers)
    assert connection.getresponse().status == 401  # the token before the method, HEAD too
    connection.close()
    assert Client(token_server, TOKEN).health()["episodes"] == 0  # nothing was opened by the refused POST


def test_the_right_token_is_served(token_server, env) -> None:
    client = Client(token_server, TOKEN)
    episode = start_episode(client, env)
    assert client.observe(episode, _good_parts(env))[0] == 200
    assert client.request("DELETE", f"/episodes/{episode}")[0] == 200
    status, _ = Client(token_server).request("GET", "/health", headers={"X-HSGON-Token": TOKEN})
    assert status == 200


# ---------------------------------------------------------------- slow and many clients


def _trickle(address: tuple[str, int], head: bytes, every_s: float, most: int) -> tuple[int, int, dict]:
    """Send ``head``, then one body byte every ``every_s`` until answered (at most ``most`` bytes):
    (status, body bytes sent, JSON answer)."""
    with socket.create_connection(address, timeout=60) as sock:
        sock.sendall(head)
        sent = 0
        while sent < most:
            readable, _, _ = select.select([sock], [], [], every_s)
            if readable:
                break
            sock.sendall(b" ")
            sent += 1
        reply = b""
        sock.settimeout(30)
        while chunk := sock.recv(65536):
            reply += chunk
    head_bytes, _, body = reply.partition(b"\r\n\r\n")
    return int(head_bytes.split()[1]), sent, json.loads(body)


class SlowCrowd:
    """``size`` clients trickling one header byte a second each, reconnecting whenever dropped (bounded)."""

    def __init__(self, address: tuple[str, int], size: int) -> None:
        self.address, self.sockets, self.dropped, self.answers = address, [], 0, set()
        for _ in range(size):
            self.sockets.append(self._open())

    def _open(self) -> socket.socket:
        sock = socket.create_connection(self.address, timeout=30)
        sock.sendall(b"GET /health HTTP/1.1\r\n")
        return sock

    def tick(self) -> None:
        for index, sock in enumerate(self.sockets):
            readable, _, _ = select.select([sock], [], [], 0)
            try:
                if readable:
                    raise ConnectionError
                sock.sendall(b"X")
            except OSError:
                data = b""
                try:
                    sock.setblocking(False)
                    data = sock.recv(4096)
                except OSError:
                    pass
                if data.startswith(b"HTTP/1.1 "):
                    self.answers.add(int(data.split()[1]))
                sock.close()
                self.dropped += 1
                self.sockets[index] = self._open()

    def close(self) -> None:
        for sock in self.sockets:
            sock.close()


def test_slow_clients_get_408_and_never_lock_out_a_quick_one(server, stack, config) -> None:
    """One body byte every 5 s gets 408 within the (default, 30 s) per-request deadline; meanwhile 64 clients
    trickling header bytes at a server with the default 16-connection cap never stop /health from answering."""
    assert server.options.request_timeout_s == DEFAULT_REQUEST_TIMEOUT_S == 30
    head = b"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n"
    trickled: list[tuple[int, int, dict]] = []
    trickler = threading.Thread(target=lambda: trickled.append(_trickle(server.server_address, head, 5.0, 19)))
    trickler.start()
    crowded = _start(config)  # every other option at its default: --max-connections 16
    crowd = SlowCrowd(crowded.server.server_address, 64)
    health = Client(crowded.server)
    answered = 0
    try:
        for _ in range(90):  # about 45 s at most; the trickler ends after about 30
            crowd.tick()
            assert health.health()["status"] == "ok"
            answered += 1
            if not trickler.is_alive():
                break
            time.sleep(0.5)
    finally:
        crowd.close()
        crowded.stop()
        trickler.join(60)
    status, sent, answer = trickled[0]
    assert (status, answer["field"]) == (408, None) and "--request-timeout" in answer["error"]
    assert sent <= 30 / 5 + 1  # answered within the 30 s deadline, long before its 100 bytes would have come
    assert answered >= 20 and crowd.dropped >= 64 and crowd.answers == {408}


def test_the_deadline_covers_the_head_and_a_connection_that_sends_nothing(stack, config) -> None:
    running = _start(config, request_timeout_s=1)
    try:
        address = running.server.server_address
        for opening in (b"", b"GET /hea", b"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Length: 9\r\n\r\n{"):
            status, sent, answer = _trickle(address, opening, 5.0, 3)
            assert (status, sent) == (408, 0) and "1 s" in answer["error"], opening
        assert Client(running.server).health()["status"] == "ok"
    finally:
        running.stop()


def test_a_client_that_does_not_read_its_answers_is_dropped(stack, config) -> None:
    """1000 pipelined /openapi.json requests (20 MB of answers) and nothing read: once the answer has been
    stuck for a deadline the connection is aborted, and the server serves on."""
    running = _start(config, request_timeout_s=1)
    try:
        request = b"GET /openapi.json HTTP/1.1\r\nHost: x\r\n\r\n"
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.settimeout(30)
        sock.connect(running.server.server_address)
        with sock:
            sock.sendall(request * 1000)
            time.sleep(4)  # reads nothing for four deadlines
            received = 0
            try:
                while chunk := sock.recv(1 << 20):
                    received += len(chunk)
            except ConnectionResetError:
                pass
        whole = len(json.dumps(Client(running.server).request("GET", "/openapi.json")[1]))
        assert received < 1000 * whole / 2, received  # cut off, far short of the answers asked for
    finally:
        running.stop()


def test_when_every_connection_is_being_served_a_new_one_gets_503(stack) -> None:
    """Requests whole and in the agent's hands are never dropped; only then is a new connection refused."""
    release = threading.Event()
    building = threading.Semaphore(0)

    def slow_robot() -> Any:
        building.release()
        release.wait(60)
        raise RuntimeError("the test's robot is never built")

    options = ServeOptions(port=0, max_connections=2)
    running = Running(stack.AgentServer(options, EpisodeStore(4, slow_robot), {}))
    client = Client(running.server)
    answers: list[tuple[int, Any]] = []
    posts = [threading.Thread(target=lambda: answers.append(client.json("POST", "/episodes", {"target": "x"})))
             for _ in range(2)]
    try:
        for post in posts:
            post.start()
        assert building.acquire(timeout=60) and building.acquire(timeout=60)
        status, body = raw(client, b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 503 and "--max-connections" in body["error"]
    finally:
        release.set()
        for post in posts:
            post.join(60)
        running.stop()
    assert [status for status, _ in answers] == [500, 500]  # our own error: one line, JSON, the service goes on


def test_an_error_in_our_code_is_a_json_500_and_the_service_goes_on(stack, capfd) -> None:
    def broken_robot() -> Any:
        raise RuntimeError("boom")

    running = Running(stack.AgentServer(ServeOptions(port=0), EpisodeStore(4, broken_robot), {}))
    try:
        client = Client(running.server)
        status, body = client.json("POST", "/episodes", {"target": "x"})
        assert (status, body["field"]) == (500, None) and "RuntimeError" in body["error"]
        assert client.health()["episodes"] == 0
    finally:
        running.stop()
    stderr = capfd.readouterr().err
    assert "internal error on POST /episodes: RuntimeError: boom" in stderr and "Traceback" not in stderr


# ---------------------------------------------------------------- options and the command line


@pytest.mark.parametrize(("options", "word"), [
    ({"host": "0.0.0.0"}, "--token"),
    ({"host": "192.168.1.5", "token": "short"}, "--token"),
    ({"token": " " * 16}, "whitespace"),
    ({"token": "\t" * 20}, "whitespace"),
    ({"token": " " + "a" * 20}, "ends"),
    ({"token": "é" * 20}, "ASCII"),
    ({"token": "a" * 10 + "\n" + "b" * 10}, "ASCII"),
    ({"port": 70000}, "--port"),
    ({"max_episodes": 0}, "--max-episodes"),
    ({"max_body_bytes": 10}, "--max-body-mb"),
    ({"max_connections": 0}, "--max-connections"),
    ({"request_timeout_s": 0.5}, "--request-timeout"),
    ({"request_timeout_s": float("nan")}, "--request-timeout"),
])
def test_unsafe_options_are_refused(options: dict, word: str) -> None:
    with pytest.raises(ServeError, match=word):
        check_options(ServeOptions(**options))


def test_oracle_perception_is_refused() -> None:
    from hsgon_local.config.run_config import make_run_config

    with pytest.raises(ServeError, match="oracle"):
        check_servable(make_run_config())


def _hsgon(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hsgon_local", *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)


@pytest.mark.parametrize(("args", "word"), [
    (["serve", "--perception", "oracle", "--port", "0"], "oracle"),
    (["serve", "--host", "0.0.0.0", "--port", "0"], "--token"),
    (["serve", "--token", " " * 16, "--port", "0"], "--token"),
    (["serve", "--port", "-5"], "--port"),
    (["serve", "--max-body-mb", "nan"], "--max-body-mb"),
    (["serve", "--request-timeout", "0"], "--request-timeout"),
    (["serve", "--plugin", "/nonexistent.py"], "--plugin"),
])
def test_cli_refuses_before_binding(args: list[str], word: str) -> None:
    result = _hsgon(*args)
    assert result.returncode == 2, result.stderr
    assert word in result.stderr and "Traceback" not in result.stderr


def test_a_plugin_that_does_not_import_is_named(tmp_path: Path) -> None:
    plugin = tmp_path / "broken_plugin.py"
    plugin.write_text("import no_such_module_anywhere\n")
    result = _hsgon("serve", "--port", "0", "--plugin", str(plugin))
    assert result.returncode == 2, result.stderr
    assert "--plugin" in result.stderr and "no_such_module_anywhere" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_without_the_serve_extra_one_line_names_it() -> None:
    """``hsgon serve`` without FastAPI: exit 2 naming the extra; the servability check (ROS 2 node) still imports."""
    code = ("import sys; sys.modules['fastapi'] = None; from hsgon_local.robot.serve import check_servable; "
            "from hsgon_local.cli import main; raise SystemExit(main(['serve', '--port', '0']))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 2, result.stderr
    assert "hsgon-local[serve]" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_for_health(port: int, process: subprocess.Popen) -> dict:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        try:
            connection = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            connection.request("GET", "/health")
            body = json.loads(connection.getresponse().read())
            connection.close()
            return body
        except OSError:
            time.sleep(0.2)
    pytest.fail("hsgon serve did not answer within 60 s")


def test_cli_default_is_model_perception(stack, tmp_path: Path) -> None:
    import signal

    from hsgon_local.config.run_config import perception_presets

    if "models" not in perception_presets():
        skip_or_fail("no models perception preset in this checkout")
    port = _free_port()
    process = subprocess.Popen([sys.executable, "-m", "hsgon_local", "serve", "--port", str(port)], cwd=ROOT,
                               stderr=subprocess.PIPE, text=True)
    try:
        health = _wait_for_health(port, process)
    finally:
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
    assert health["config"]["perception"] == "models", stderr
    assert process.returncode == 0 and "Traceback" not in stderr


def test_cli_serves_with_a_plugin_and_stops_on_sigterm(stack, tmp_path: Path) -> None:
    """The real command: a plugin registers the adapters, a config file names them, SIGTERM ends it with 0."""
    import signal

    from hsgon_local.config.toml_io import config_to_toml

    config_file = tmp_path / "run.toml"
    config_file.write_text(config_to_toml(fcp.flat_colour_config(SCENE)))
    port = _free_port()
    process = subprocess.Popen([sys.executable, "-m", "hsgon_local", "serve", "--port", str(port), "--plugin",
                                str(ROOT / "examples" / "flat_colour_perception.py"), "--config", str(config_file)],
                               cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        body = _wait_for_health(port, process)
        assert body["config"]["detector"] == "flat-colour-detector"
    finally:
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr
    assert "stopped" in stderr and "Traceback" not in stderr


def test_a_map_that_grows_several_times_and_is_replaced_over_http(server, env) -> None:
    """Frames whose meta carries a growing free space (three growths), then a different one altogether: every
    answer is an action, the agent plans on the latest map, and what it observed stays observed where cells stay."""
    client = Client(server)
    points = env.grid.points
    order = np.argsort(np.hypot(points[:, 0] - env.pose.x, points[:, 1] - env.pose.z))
    status, body = client.json("POST", "/episodes", {"target": "bread", "seed": 3,
                                                      "free_space": points[order[:20]].tolist()})
    episode = body["id"]
    robot = server.episodes.get(episode).robot
    for size in (40, 80, len(points)):  # growth, three times
        status, body = client.observe(episode, _good_parts(env, free_space=points[order[:size]].tolist()))
        assert status == 200 and len(robot.agent.grid.points) == size, body
    seen = {c for c, on in zip(robot.agent.grid.cells, robot.agent.observed(), strict=True) if on}
    assert seen
    moved = (points + 1.0).tolist()  # a full replacement: the same shape one metre away
    status, body = client.observe(episode, _good_parts(env, free_space=moved))
    assert status == 200 and len(robot.agent.grid.points) == len(points)
    shared = set(robot.agent.grid.cells)
    assert {c for c, on in zip(robot.agent.grid.cells, robot.agent.observed(), strict=True) if on} >= seen & shared
    answers = [client.observe(episode, _good_parts(env)) for _ in range(8)]
    assert all(status == 200 for status, _ in answers) and answers[-1][1]["action"] == "navigate_to"
    assert tuple(answers[-1][1]["point"]) in {tuple(p) for p in robot.agent.grid.points.tolist()}
    client.request("DELETE", f"/episodes/{episode}")
