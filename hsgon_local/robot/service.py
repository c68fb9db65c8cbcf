"""What ``hsgon serve`` needs without an HTTP stack: the options and their checks, the servability check the
ROS 2 node shares, and the episode store. ``hsgon_local.robot.serve_http`` (the FastAPI side) and
``hsgon_local.robot.serve`` (which imports that side lazily) both build on it, so neither imports the other back.
"""

from __future__ import annotations

import math
import re
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hsgon_local.config.run_config import RunConfig
from hsgon_local.robot.agent import RobotAgent
from hsgon_local.types.errors import UserError

LOOPBACK = ("127.0.0.1", "localhost", "::1")
DEFAULT_MAX_BODY = 32 * 1024 * 1024  # bytes: two 4096 x 4096 PNGs would not fit, two 1080p frames do
DEFAULT_MAX_EPISODES = 8
DEFAULT_MAX_CONNECTIONS = 16
DEFAULT_REQUEST_TIMEOUT_S = 30.0  # a whole request (head and body) must arrive within this
MIN_TOKEN_CHARS = 16
HTTP_PACKAGES = ("fastapi", "starlette", "pydantic", "pydantic_core", "uvicorn", "h11", "python_multipart", "anyio")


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
    request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S


def check_token(token: str) -> None:
    """A token travels in an HTTP header: long enough to guess at no rate, and text a header carries intact."""
    hint = "(e.g. `python -c \"import secrets; print(secrets.token_hex(16))\"`)"
    if len(token) < MIN_TOKEN_CHARS:
        raise ServeError(f"--token must be at least {MIN_TOKEN_CHARS} characters {hint}")
    if not token.strip():
        raise ServeError(f"--token is all whitespace: give a secret {hint}")
    if not (token.isascii() and token.isprintable()) or token != token.strip():
        raise ServeError("--token must be printable ASCII without spaces at its ends (an HTTP header carries "
                         f"nothing else intact) {hint}")


def check_options(options: ServeOptions) -> ServeOptions:
    """Refuse what would expose the agent or exhaust the machine, naming the option."""
    if not 0 <= options.port <= 65535:
        raise ServeError(f"--port must be 0..65535 (0: any free port), got {options.port}")
    if options.token is not None:
        check_token(options.token)
    if options.host not in LOOPBACK and not options.token:
        raise ServeError(f"--host {options.host} serves other machines: give --token T (or $HSGON_SERVE_TOKEN) so "
                         "every request must carry it, or keep the default --host 127.0.0.1")
    if not 1024 <= options.max_body_bytes <= 512 * 1024 * 1024:
        raise ServeError(f"--max-body-mb must be between 0.001 and 512, got {options.max_body_bytes / 2**20:g}")
    if not 1 <= options.max_episodes <= 256:
        raise ServeError(f"--max-episodes must be 1..256, got {options.max_episodes}")
    if not 1 <= options.max_connections <= 256:
        raise ServeError(f"--max-connections must be 1..256, got {options.max_connections}")
    if not (math.isfinite(options.request_timeout_s) and 1 <= options.request_timeout_s <= 600):
        raise ServeError(f"--request-timeout must be 1..600 seconds, got {options.request_timeout_s:g}")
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


class LockedEncoder:
    """One text encoder shared by every episode's backend, used by one thread at a time."""

    def __init__(self, encoder: Any) -> None:
        self._encoder, self._lock = encoder, threading.Lock()
        self.name = encoder.name

    def encode(self, texts: Any) -> Any:
        with self._lock:
            return self._encoder.encode(texts)


class Episode:
    """One open episode: its agent, how it was started, and a lock that serves its requests one at a time."""

    def __init__(self, robot: RobotAgent, start: dict[str, Any]) -> None:
        self.robot, self.start, self.lock = robot, start, threading.Lock()
        self.started = False

    def begin(self, free_space: Any, grid_size: float) -> None:
        start = self.start
        self.robot.reset(start["target"], free_space, start["setting"], start["seed"], grid_size)
        self.started = True

    def step(self, rgb: Any, depth: Any, meta: dict[str, Any]) -> dict[str, Any]:
        """One observation (decoded images and a validated meta) in, the next action out."""
        with self.lock:
            # every check before any change: a refused request leaves the episode as it was (its map, its last move)
            observation = self.robot.frame(rgb, depth, meta["pose"], meta["intrinsics"])
            if meta.get("blocked"):
                self.robot.check_blocked()
            if meta.get("free_space") is not None and self.started:
                self.robot.update_free_space(meta["free_space"], meta.get("grid_size"))  # checked, then applied
            elif not self.started:  # no free_space at all: the agent builds its own map from depth
                self.begin(meta.get("free_space"), meta.get("grid_size") or self.start["grid_size"])
            if meta.get("blocked"):
                self.robot.report_blocked()
            action = self.robot.act_on(observation)
            return {**action.to_json(), "frame": self.robot.steps}

    def graph(self) -> dict[str, Any]:
        with self.lock:
            return finite_json(self.robot.graph())

    def timings(self) -> dict[str, Any]:
        with self.lock:
            return finite_json(self.robot.timings())


class EpisodeStore:
    """Open episodes by id, at most ``cap`` of them; each one a fresh ``RobotAgent``."""

    def __init__(self, cap: int, make_robot: Callable[[], RobotAgent]) -> None:
        self.cap, self.make_robot = cap, make_robot
        self._episodes: dict[str, Episode | None] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._episodes)

    def open(self, start: dict[str, Any]) -> str:
        """A new episode from already validated fields (target, setting, seed, free_space, grid_size)."""
        with self._lock:
            if len(self._episodes) >= self.cap:
                raise RequestError(429, f"{self.cap} episodes are open (the --max-episodes cap): DELETE one first")
            episode_id = uuid.uuid4().hex
            self._episodes[episode_id] = None  # hold the slot while the agent is built
        try:
            episode = Episode(self.make_robot(), start)
            if start.get("free_space") is not None:
                episode.begin(start["free_space"], start["grid_size"])
        except BaseException:
            with self._lock:
                self._episodes.pop(episode_id, None)
            raise
        with self._lock:
            self._episodes[episode_id] = episode
        return episode_id

    def get(self, episode_id: str) -> Episode:
        episode = self._episodes.get(episode_id)
        if episode is None:
            raise RequestError(404, f"no open episode {episode_id[:100]} (ended, or never started)", "id")
        return episode

    def close(self, episode_id: str) -> None:
        with self._lock:
            if self._episodes.get(episode_id) is None:
                raise RequestError(404, f"no open episode {episode_id[:100]}", "id")
            del self._episodes[episode_id]


def field_of(message: str) -> str | None:
    """The field a robot-input message names first (``pose.x``, ``depth``, ...)."""
    match = re.match(r"^([a-z_]+(?:\.[a-z_]+)?)\b", message)
    return match.group(1) if match else None


def finite_json(value: Any) -> Any:
    """JSON has no NaN or Infinity: such numbers become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value
