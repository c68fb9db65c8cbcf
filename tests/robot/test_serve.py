"""``hsgon serve``: a whole episode over HTTP answers what the library answers, and every bad request gets its
documented status and a JSON error naming the field, after which the server still serves.

The server runs in this process on 127.0.0.1 (port 0: a free one) with the flat-colour perception of
``examples/flat_colour_perception.py`` (the frames' own colours: nothing a robot could not send), so decisions
go to real workspaces. Every request loop is bounded.
"""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys
import threading
import uuid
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
from hsgon_local.robot.serve import ServeError, ServeOptions, check_options, check_servable, make_server  # noqa: E402
from tests.conftest import skip_or_fail  # noqa: E402

SCENE = "FloorPlan1"
TOKEN = "t0ken-for-the-tests-0123456789"
MAX_BODY = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def config():
    return fcp.flat_colour_config(SCENE)


def _start(config, **options: Any) -> Any:
    server = make_server(config, ServeOptions(port=0, max_body_bytes=MAX_BODY, **options))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    return server, thread


@pytest.fixture(scope="module")
def server(config) -> Iterator[Any]:
    server, thread = _start(config, max_episodes=3)
    yield server
    server.shutdown()
    server.server_close()
    thread.join(5)


@pytest.fixture(scope="module")
def token_server(config) -> Iterator[Any]:
    server, thread = _start(config, token=TOKEN)
    yield server
    server.shutdown()
    server.server_close()
    thread.join(5)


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
        connection = http.client.HTTPConnection(self.host, self.port, timeout=30)
        all_headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        all_headers.update(headers or {})
        try:
            connection.request(method, path, body=body, headers=all_headers)
            response = connection.getresponse()
            return response.status, json.loads(response.read())
        finally:
            connection.close()

    def json(self, method: str, path: str, payload: Any) -> tuple[int, Any]:
        return self.request(method, path, json.dumps(payload).encode(), {"Content-Type": "application/json"})

    def observe(self, episode: str, parts: dict[str, bytes]) -> tuple[int, Any]:
        body, content_type = multipart(parts)
        return self.request("POST", f"/episodes/{episode}/observations", body, {"Content-Type": content_type})

    def health(self) -> dict:
        status, body = self.request("GET", "/health")
        assert status == 200 and body["status"] == "ok"
        return body


def multipart(parts: dict[str, bytes]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    chunks = []
    for name, data in parts.items():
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


def _good_parts(env: Any) -> dict[str, bytes]:
    observation = env.observe()
    return frame_parts(observation.rgb, depth_to_mm(observation.depth), observation.pose, observation.intrinsics)


def _bad_requests(env: Any) -> list[tuple[str, Any, int, str | None]]:
    """(what, how to send it, status, field named)."""
    good = _good_parts(env)
    observation = env.observe()
    small = frame_parts(observation.rgb, depth_to_mm(observation.depth)[:100, :100], observation.pose,
                        observation.intrinsics)
    meta = json.loads(good["meta"])
    return [
        ("malformed JSON", lambda c, e: c.request("POST", "/episodes", b"{target: bread", {}), 400, "body"),
        ("JSON not an object", lambda c, e: c.json("POST", "/episodes", ["bread"]), 400, "body"),
        ("missing target", lambda c, e: c.json("POST", "/episodes", {"seed": 1}), 400, "target"),
        ("unknown field", lambda c, e: c.json("POST", "/episodes", {"target": "x", "speed": 1}), 400, "speed"),
        ("empty target", lambda c, e: c.json("POST", "/episodes", {"target": "", "free_space": [[0, 0]]}), 400, "target"),
        ("NaN in free space", lambda c, e: c.request("POST", "/episodes", b'{"target": "x", "free_space": [[NaN, 0]]}'),
         400, "body"),
        ("wrong-size depth", lambda c, e: c.observe(e, small), 400, "depth"),
        ("depth as 8-bit", lambda c, e: c.observe(e, {**good, "depth": encode_png(observation.rgb)}), 400, "depth"),
        ("rgb not a PNG", lambda c, e: c.observe(e, {**good, "rgb": b"\x89PNG garbage"}), 400, "rgb"),
        ("missing depth part", lambda c, e: c.observe(e, {"rgb": good["rgb"], "meta": good["meta"]}), 400, "depth"),
        ("meta not JSON", lambda c, e: c.observe(e, {**good, "meta": b"pose=1"}), 400, "meta"),
        ("missing pose", lambda c, e: c.observe(e, {**good, "meta": json.dumps(
            {"intrinsics": meta["intrinsics"]}).encode()}), 400, "meta.pose"),
        ("pose without y", lambda c, e: c.observe(e, {**good, "meta": json.dumps(
            {**meta, "pose": {"x": 0, "z": 0}}).encode()}), 400, "pose.y"),
        ("not multipart", lambda c, e: c.request("POST", f"/episodes/{e}/observations", b"{}",
                                                 {"Content-Type": "application/json"}), 415, "Content-Type"),
        ("unknown episode", lambda c, e: c.request("GET", f"/episodes/{'0' * 32}/graph"), 404, "id"),
        ("unknown path", lambda c, e: c.request("GET", "/admin"), 404, "path"),
        ("wrong method", lambda c, e: c.request("GET", "/episodes"), 405, "method"),
        ("no Content-Length", lambda c, e: _raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\n\r\n"), 411, "Content-Length"),
        ("body cut short", lambda c, e: _raw(c, b"POST /episodes HTTP/1.1\r\nHost: x\r\nContent-Length: 50\r\n\r\n{}"),
         408, "Content-Length"),
    ]


def _raw(client: Client, data: bytes) -> tuple[int, Any]:
    with socket.create_connection((client.host, client.port), timeout=30) as sock:
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


def test_bad_requests_get_the_documented_answer_and_the_server_keeps_serving(server, env) -> None:
    client = Client(server)
    episode = start_episode(client, env)
    for what, send, status, field in _bad_requests(env):
        got_status, body = send(client, episode)
        assert (got_status, body.get("field")) == (status, field), (what, body)
        assert isinstance(body["error"], str) and 0 < len(body["error"]) < 1000, what
        assert "Traceback" not in body["error"]
        assert client.health()["status"] == "ok", what
    # the episode was not disturbed by the refused frames: it still answers its first action
    status, body = client.observe(episode, _good_parts(env))
    assert status == 200 and body["frame"] == 1 and body["action"] == "rotate"
    client.request("DELETE", f"/episodes/{episode}")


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


def test_free_space_may_come_with_the_first_frame(server, env, config) -> None:
    client = Client(server)
    status, body = client.json("POST", "/episodes", {"target": "bread", "seed": 3})
    episode = body["id"]
    status, body = client.observe(episode, _good_parts(env))
    assert (status, body["field"]) == (400, "free_space")
    observation = env.observe()
    parts = frame_parts(observation.rgb, depth_to_mm(observation.depth), observation.pose, observation.intrinsics,
                        free_space=env.grid.points.tolist(), grid_size=env.grid.grid_size)
    status, body = client.observe(episode, parts)
    assert status == 200 and body["action"] == "rotate"
    client.request("DELETE", f"/episodes/{episode}")


@pytest.mark.parametrize("header", [None, "Bearer wrong-token-0123456789", f"Basic {TOKEN}", f"Bearer {TOKEN}x"])
def test_a_wrong_or_missing_token_gets_401(token_server, header: str | None) -> None:
    client = Client(token_server)
    headers = {"Authorization": header} if header else {}
    for method, path, body in (("GET", "/health", None), ("POST", "/episodes", b'{"target": "bread"}'),
                               ("GET", f"/episodes/{'a' * 32}/graph", None)):
        status, answer = client.request(method, path, body, headers)
        assert (status, answer["field"]) == (401, "Authorization")
    assert Client(token_server, TOKEN).health()["episodes"] == 0  # nothing was opened by the refused POST


def test_the_right_token_is_served(token_server, env) -> None:
    client = Client(token_server, TOKEN)
    episode = start_episode(client, env)
    assert client.observe(episode, _good_parts(env))[0] == 200
    assert client.request("DELETE", f"/episodes/{episode}")[0] == 200


@pytest.mark.parametrize(("options", "word"), [
    ({"host": "0.0.0.0"}, "--token"),
    ({"host": "192.168.1.5", "token": "short"}, "--token"),
    ({"port": 70000}, "--port"),
    ({"max_episodes": 0}, "--max-episodes"),
    ({"max_body_bytes": 10}, "--max-body-mb"),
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
    (["serve", "--port", "-5"], "--port"),
    (["serve", "--max-body-mb", "nan"], "--max-body-mb"),
    (["serve", "--plugin", "/nonexistent.py"], "--plugin"),
])
def test_cli_refuses_before_binding(args: list[str], word: str) -> None:
    result = _hsgon(*args)
    assert result.returncode == 2, result.stderr
    assert word in result.stderr and "Traceback" not in result.stderr


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_for_health(port: int, process: subprocess.Popen) -> dict:
    import time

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


def test_cli_default_is_model_perception(tmp_path: Path) -> None:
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


def test_cli_serves_with_a_plugin_and_stops_on_sigterm(tmp_path: Path) -> None:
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
