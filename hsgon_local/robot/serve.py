"""``hsgon serve``: the robot agent (``hsgon_local.robot.agent``) behind a small HTTP/JSON service, standard library only.

For robot stacks not written in Python. One episode is one ``RobotAgent`` (its own graph, ranker state and
timer: nothing leaks between episodes); its requests are served one at a time, episodes side by side.

    GET    /health                        {"status": "ok", "episodes": n, ...}
    POST   /episodes                      {"target": "mug", "setting"?, "seed"?, "free_space"?: [[x, z], ...],
                                           "grid_size"?}                         -> 201 {"id": ...}
    POST   /episodes/{id}/observations    multipart/form-data: rgb (PNG), depth (16-bit PNG, mm), meta (JSON:
                                           pose, intrinsics, optionally free_space, grid_size) -> the next action
    GET    /episodes/{id}/graph           the global scene graph so far
    GET    /episodes/{id}/timings         per-stage calls, seconds and counters
    DELETE /episodes/{id}                 ends the episode (frees its slot)

What it refuses, each with a JSON body ``{"error": message, "field": name}``: a missing or wrong token
when one is set (401); an unknown path (404) or method (405); a body without Content-Length (411) or
larger than the limit (413, refused before any of it is read); a body that is not the JSON or multipart
the path wants (400/415), a body shorter than its Content-Length (408), a missing or malformed field,
images that disagree with the intrinsics (400); more open episodes than the cap (429); more connections at
once than the cap (503). An error in our own code answers 500 with a one-line message and the server goes
on. It binds to 127.0.0.1 unless told otherwise, and another address is only served with a token
(``check_options``).
"""

from __future__ import annotations

import hmac
import json
import math
import re
import sys
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from hsgon_local.config.run_config import RunConfig
from hsgon_local.robot.agent import RobotAgent, RobotInputError, decode_png
from hsgon_local.types.errors import UserError

LOOPBACK = ("127.0.0.1", "localhost", "::1")
DEFAULT_MAX_BODY = 32 * 1024 * 1024  # bytes: two 4096 x 4096 PNGs would not fit, two 1080p frames do
DEFAULT_MAX_EPISODES = 8
DEFAULT_MAX_CONNECTIONS = 16
SOCKET_TIMEOUT_S = 30.0  # a client that stops sending mid-request frees its thread after this
MIN_TOKEN_CHARS = 16
EPISODE_PATH = re.compile(r"^/episodes/([0-9a-f]{32})(/observations|/graph|/timings)?$")
EPISODE_FIELDS = {"target", "setting", "seed", "free_space", "grid_size"}
META_FIELDS = {"pose", "intrinsics", "free_space", "grid_size"}


class ServeError(UserError):
    """A ``hsgon serve`` option that can't be used (an address without a token, a bad limit)."""


class RequestError(Exception):
    """A request the service answers with a 4xx status and a JSON error naming the field."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status, self.field = status, field


@dataclass(frozen=True)
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    max_body_bytes: int = DEFAULT_MAX_BODY
    max_episodes: int = DEFAULT_MAX_EPISODES
    max_connections: int = DEFAULT_MAX_CONNECTIONS


def check_options(options: ServeOptions) -> ServeOptions:
    """Refuse what would expose the agent or exhaust the machine, naming the option."""
    if not 0 <= options.port <= 65535:
        raise ServeError(f"--port must be 0..65535 (0: any free port), got {options.port}")
    if options.token is not None and len(options.token) < MIN_TOKEN_CHARS:
        raise ServeError(f"--token must be at least {MIN_TOKEN_CHARS} characters (e.g. `python -c "
                         "\"import secrets; print(secrets.token_hex(16))\"`)")
    if options.host not in LOOPBACK and not options.token:
        raise ServeError(f"--host {options.host} serves other machines: give --token T (or $HSGON_SERVE_TOKEN) so "
                         "every request must carry it, or keep the default --host 127.0.0.1")
    if not 1024 <= options.max_body_bytes <= 512 * 1024 * 1024:
        raise ServeError(f"--max-body-mb must be between 0.001 and 512, got {options.max_body_bytes / 2**20:g}")
    if not 1 <= options.max_episodes <= 256:
        raise ServeError(f"--max-episodes must be 1..256, got {options.max_episodes}")
    if not 1 <= options.max_connections <= 256:
        raise ServeError(f"--max-connections must be 1..256, got {options.max_connections}")
    return options


def check_servable(config: RunConfig) -> None:
    """Frames over HTTP carry no simulator truth: oracle perception could answer none of them."""
    oracle = [role for role in ("detector", "lvlm", "segmenter")
              if getattr(config, role).type_name.startswith("oracle")]
    if oracle:
        raise ServeError(f"the {', '.join(oracle)} of this run {'is' if len(oracle) == 1 else 'are'} oracle "
                         f"({config.perception} perception), which reads the simulator's ground truth; a robot's frames "
                         "have none. Give model perception: --detector/--lvlm/--segmenter, or a --config file naming them")


# ---------------------------------------------------------------- episodes


class _LockedEncoder:
    """One text encoder shared by every episode's backend, used by one thread at a time."""

    def __init__(self, encoder: Any) -> None:
        self._encoder, self._lock = encoder, threading.Lock()
        self.name = encoder.name

    def encode(self, texts: Any) -> Any:
        with self._lock:
            return self._encoder.encode(texts)


class _Episode:
    def __init__(self, robot: RobotAgent, start: dict[str, Any]) -> None:
        self.robot, self.start, self.lock = robot, start, threading.Lock()
        self.started = False


class EpisodeStore:
    """Open episodes by id, at most ``cap`` of them; each one a fresh ``RobotAgent``."""

    def __init__(self, config: RunConfig, cap: int, make_robot: Callable[[], RobotAgent]) -> None:
        self.config, self.cap, self.make_robot = config, cap, make_robot
        self._episodes: dict[str, _Episode] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._episodes)

    def open(self, body: dict[str, Any]) -> str:
        start = _episode_start(body)
        with self._lock:
            if len(self._episodes) >= self.cap:
                raise RequestError(429, f"{self.cap} episodes are open (the --max-episodes cap): DELETE one first")
            episode_id = uuid.uuid4().hex
            self._episodes[episode_id] = None  # type: ignore[assignment] # hold the slot while the agent is built
        try:
            episode = _Episode(self.make_robot(), start)
            if start.get("free_space") is not None:
                _reset(episode, start["free_space"], start["grid_size"])
        except BaseException:
            with self._lock:
                self._episodes.pop(episode_id, None)
            raise
        with self._lock:
            self._episodes[episode_id] = episode
        return episode_id

    def get(self, episode_id: str) -> _Episode:
        episode = self._episodes.get(episode_id)
        if episode is None:
            raise RequestError(404, f"no open episode {episode_id} (ended, or never started)", "id")
        return episode

    def close(self, episode_id: str) -> None:
        with self._lock:
            if self._episodes.get(episode_id) is None:
                raise RequestError(404, f"no open episode {episode_id}", "id")
            del self._episodes[episode_id]


def _episode_start(body: Any) -> dict[str, Any]:
    if not isinstance(body, dict):
        raise RequestError(400, "the body must be a JSON object like {\"target\": \"mug\"}", "body")
    unknown = sorted(set(body) - EPISODE_FIELDS)
    if unknown:
        raise RequestError(400, f"unknown field(s) {', '.join(unknown)[:200]}; fields: {', '.join(sorted(EPISODE_FIELDS))}",
                           unknown[0][:80])
    if "target" not in body:
        raise RequestError(400, "missing field target (the object to find, e.g. \"mug\")", "target")
    return {"target": body["target"], "setting": body.get("setting"), "seed": body.get("seed", 0),
            "free_space": body.get("free_space"), "grid_size": body.get("grid_size", 0.25)}


def _reset(episode: _Episode, free_space: Any, grid_size: Any) -> None:
    start = episode.start
    episode.robot.reset(start["target"], free_space, start["setting"], start["seed"], grid_size)
    episode.started = True


# ---------------------------------------------------------------- requests


def _field_of(message: str) -> str | None:
    """The field a robot-input message names first (``pose.x``, ``depth``, ...)."""
    match = re.match(r"^([a-z_]+(?:\.[a-z_]+)?)\b", message)
    return match.group(1) if match else None


def parse_multipart(content_type: str, body: bytes) -> dict[str, bytes]:
    """The parts of a multipart/form-data body by name (standard library ``email`` parser)."""
    from email import policy
    from email.parser import BytesParser

    if not content_type.lower().startswith("multipart/form-data") or "boundary=" not in content_type:
        raise RequestError(415, "observations must be multipart/form-data with parts rgb, depth and meta",
                           "Content-Type")
    message = BytesParser(policy=policy.HTTP).parsebytes(
        b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body)
    parts: dict[str, bytes] = {}
    if message.is_multipart():
        for part in message.iter_parts():
            name = part.get_param("name", header="content-disposition")
            if isinstance(name, str) and name not in parts:
                parts[name] = part.get_payload(decode=True) or b""
    return parts


def _json(data: bytes, field: str) -> Any:
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise RequestError(400, f"{field} is not valid JSON ({str(exc)[:100]})", field) from None


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def observation_inputs(parts: dict[str, bytes]) -> tuple[Any, Any, dict[str, Any]]:
    missing = [name for name in ("rgb", "depth", "meta") if name not in parts]
    if missing:
        raise RequestError(400, f"missing part(s) {', '.join(missing)} (multipart: rgb PNG, depth 16-bit PNG in mm, "
                           "meta JSON)", missing[0])
    meta = _json(parts["meta"], "meta")
    if not isinstance(meta, dict):
        raise RequestError(400, "meta must be a JSON object with pose and intrinsics", "meta")
    unknown = sorted(set(meta) - META_FIELDS)
    if unknown:
        raise RequestError(400, f"meta has unknown field(s) {', '.join(unknown)[:200]}; fields: "
                           f"{', '.join(sorted(META_FIELDS))}", f"meta.{unknown[0][:80]}")
    for name in ("pose", "intrinsics"):
        if name not in meta:
            raise RequestError(400, f"missing field meta.{name}", f"meta.{name}")
    return decode_png(parts["rgb"], "rgb", depth=False), decode_png(parts["depth"], "depth", depth=True), meta


def finite_json(value: Any) -> Any:
    """JSON has no NaN or Infinity: such numbers become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


class Handler(BaseHTTPRequestHandler):
    server: AgentServer
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S
    server_version = "hsgon-serve"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        if self.server.log:
            sys.stderr.write(f"hsgon serve: {self.address_string()} {format % args}\n")

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        self._serve("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._serve("POST")

    def do_DELETE(self) -> None:  # noqa: N802
        self._serve("DELETE")

    def do_PUT(self) -> None:  # noqa: N802
        self._serve("PUT")

    def _serve(self, method: str) -> None:
        try:
            self._authorise()
            status, payload = self._route(method, self.path.split("?", 1)[0])
        except RequestError as exc:
            status, payload = exc.status, {"error": str(exc), "field": exc.field}
        except RobotInputError as exc:
            status, payload = 400, {"error": str(exc), "field": _field_of(str(exc))}
        except UserError as exc:
            status, payload = 422, {"error": str(exc)[:900], "field": None}
        except Exception as exc:  # noqa: BLE001 - one bad request never stops the service
            sys.stderr.write(f"hsgon serve: internal error on {method} {self.path[:100]}: "
                             f"{type(exc).__name__}: {str(exc)[:300]}\n")
            status, payload = 500, {"error": f"internal error ({type(exc).__name__}); the request was not served",
                                    "field": None}
        self._send(status, payload)

    def _authorise(self) -> None:
        token = self.server.options.token
        if token is None:
            return
        given = self.headers.get("Authorization", "")
        given = given[7:] if given.startswith("Bearer ") else self.headers.get("X-HSGON-Token", "")
        if not hmac.compare_digest(given.encode("utf-8", "replace"), token.encode()):
            self.close_connection = True  # don't read an unauthorised body
            raise RequestError(401, "missing or wrong token: send 'Authorization: Bearer <token>'", "Authorization")

    def _body(self) -> bytes:
        length_text = self.headers.get("Content-Length")
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise RequestError(411, "chunked bodies are not accepted: send Content-Length", "Content-Length")
        if length_text is None:
            self.close_connection = True
            raise RequestError(411, "a body needs a Content-Length header", "Content-Length")
        try:
            length = int(length_text)
        except ValueError:
            length = -1
        if length < 0:
            self.close_connection = True
            raise RequestError(400, f"Content-Length must be a whole number of bytes, got {length_text[:40]!r}",
                               "Content-Length")
        if length > self.server.options.max_body_bytes:
            self.close_connection = True  # refused before any of it is read: the connection is dropped after
            raise RequestError(413, f"the body is {length} bytes, more than the {self.server.options.max_body_bytes}-"
                               "byte limit (--max-body-mb)", "Content-Length")
        try:
            body = self.rfile.read(length)
        except TimeoutError:
            body = b""
        if len(body) != length:
            self.close_connection = True
            raise RequestError(408, f"the body ended after {len(body)} of its {length} bytes (or the client stalled for "
                               f"{SOCKET_TIMEOUT_S:.0f} s)", "Content-Length")
        return body

    def _route(self, method: str, path: str) -> tuple[int, Any]:
        store = self.server.episodes
        if path == "/health":
            self._allow(method, "GET")
            return 200, {"status": "ok", "episodes": len(store), "max_episodes": store.cap,
                         "config": self.server.describe}
        if path == "/episodes":
            self._allow(method, "POST")
            return 201, {"id": store.open(_json(self._body(), "body"))}
        match = EPISODE_PATH.match(path)
        if match is None:
            raise RequestError(404, f"no such path {path[:100]}; see GET /health and POST /episodes", "path")
        episode_id, tail = match.group(1), match.group(2)
        if tail is None:
            self._allow(method, "DELETE")
            store.close(episode_id)
            return 200, {"id": episode_id, "closed": True}
        episode = store.get(episode_id)
        if tail == "/observations":
            self._allow(method, "POST")
            return 200, self._observe(episode)
        self._allow(method, "GET")
        with episode.lock:
            return 200, finite_json(episode.robot.graph() if tail == "/graph" else episode.robot.timings())

    def _observe(self, episode: _Episode) -> dict[str, Any]:
        body = self._body()
        rgb, depth, meta = observation_inputs(parse_multipart(self.headers.get("Content-Type", ""), body))
        with episode.lock:
            if "free_space" in meta:
                if episode.started:
                    episode.robot.update_free_space(meta["free_space"], meta.get("grid_size"))
                else:
                    _reset(episode, meta["free_space"], meta.get("grid_size", episode.start["grid_size"]))
            if not episode.started:
                raise RequestError(400, "no free-space grid yet: send free_space in POST /episodes or in this meta",
                                   "free_space")
            action = episode.robot.act(rgb, depth, meta["pose"], meta["intrinsics"])
            return {**action.to_json(), "frame": episode.robot.steps}

    def _allow(self, method: str, allowed: str) -> None:
        if method != allowed:
            raise RequestError(405, f"{method} is not served here; use {allowed}", "method")

    def _send(self, status: int, payload: Any) -> None:
        data = (json.dumps(payload, sort_keys=True, allow_nan=False) + "\n").encode()
        try:
            self.send_response(status, HTTPStatus(status).phrase)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True  # the client went away: nothing to answer


class AgentServer(ThreadingHTTPServer):
    """A threading HTTP server with a cap on connections served at once (beyond it: 503 at once)."""

    daemon_threads = True
    block_on_close = False

    def __init__(self, options: ServeOptions, config: RunConfig, make_robot: Callable[[], RobotAgent],
                 describe: dict[str, Any], log: bool = False) -> None:
        self.options, self.log, self.describe = options, log, describe
        self.episodes = EpisodeStore(config, options.max_episodes, make_robot)
        self._slots = threading.BoundedSemaphore(options.max_connections)
        super().__init__((options.host, options.port), Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                body = b'{"error": "too many connections at once; retry shortly", "field": null}\n'
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Connection: close\r\nContent-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A connection that broke outside a request (reset, timeout): one line, never a traceback."""
        error = sys.exc_info()[1]
        sys.stderr.write(f"hsgon serve: connection from {client_address[0]} dropped ({type(error).__name__})\n")

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


def make_server(config: RunConfig, options: ServeOptions, log: bool = False) -> AgentServer:
    """A bound (not yet serving) server; every episode gets its own agent over the run's adapters.

    The run's models are built once here, so a bad model file fails now, not at the first episode."""
    from hsgon_local.config.backends import make_backend
    from hsgon_local.config.run_config import BuildContext

    check_options(options)
    config = config.validated()
    encoder = _LockedEncoder(config.text_encoder.build(BuildContext(seed=config.seed)))
    probe = make_backend(config, text_encoder=encoder)

    def make_robot() -> RobotAgent:
        return RobotAgent(config, text_encoder=encoder)

    return AgentServer(options, config, make_robot, probe.describe(), log=log)
