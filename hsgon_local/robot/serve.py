"""``hsgon serve``: the robot agent (``hsgon_local.robot.agent``) behind an HTTP/JSON service.

For robot stacks not written in Python. One episode is one ``RobotAgent`` (its own graph, ranker state and
timer: nothing leaks between episodes); its requests are served one at a time, episodes side by side.

    GET    /health                        {"status": "ok", "episodes": n, ...}
    GET    /openapi.json                  the OpenAPI schema of all of this (for generated clients)
    POST   /episodes                      {"target": "mug", "setting"?, "seed"?, "free_space"?: [[x, z], ...],
                                           "grid_size"?}                         -> 201 {"id": ...}
    POST   /episodes/{id}/observations    multipart/form-data: rgb (PNG), depth (16-bit PNG, mm), meta (JSON:
                                           pose, intrinsics, optionally free_space, grid_size, blocked)
                                           -> the next action
    GET    /episodes/{id}/graph           the global scene graph so far
    GET    /episodes/{id}/timings         per-stage calls, seconds and counters
    DELETE /episodes/{id}                 ends the episode (frees its slot)

An episode whose first frame brings no ``free_space`` (nor its start) runs without a given map: the agent builds
its own from the depth frames, and each ``navigate_to`` answer carries the ``path`` it planned on it. A later
``free_space`` replaces the map (growth, shrinking or a new one); ``blocked: true`` says the last ``navigate_to``
was not finished (the agent marks the cell it could not enter occupied and chooses again, never the same goal).

The HTTP side (a FastAPI application under uvicorn, the ``serve`` extra) is ``hsgon_local.robot.serve_http``,
imported only by ``make_server``; what needs no HTTP stack (the options and their checks, the servability check
the ROS 2 node shares, the episodes) is ``hsgon_local.robot.service``, re-exported here. It binds to 127.0.0.1
unless told otherwise, and another address is only served with a token (``check_options``).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from hsgon_local.config.run_config import RunConfig
from hsgon_local.robot.agent import RobotAgent
from hsgon_local.robot.service import (  # the options, checks and episodes: re-exported for callers of serve
    DEFAULT_MAX_BODY,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_EPISODES,
    DEFAULT_REQUEST_TIMEOUT_S,
    HTTP_PACKAGES,
    LOOPBACK,
    MIN_TOKEN_CHARS,
    Episode,
    EpisodeStore,
    LockedEncoder,
    RequestError,
    ServeError,
    ServeOptions,
    check_options,
    check_servable,
    check_token,
    field_of,
    finite_json,
)
from hsgon_local.types.errors import missing_extra

__all__ = ["DEFAULT_MAX_BODY", "DEFAULT_MAX_CONNECTIONS", "DEFAULT_MAX_EPISODES", "DEFAULT_REQUEST_TIMEOUT_S",
    "HTTP_PACKAGES", "LOOPBACK", "MIN_TOKEN_CHARS", "Episode", "EpisodeStore", "LockedEncoder", "RequestError",
    "ServeError", "ServeOptions", "check_options", "check_servable", "check_token", "field_of", "finite_json",
    "http_stack", "make_server"]


def http_stack() -> ModuleType:
    """The HTTP side (FastAPI, uvicorn, python-multipart); their absence names the extra that brings them."""
    try:
        from hsgon_local.robot import serve_http
    except ImportError as exc:
        if (exc.name or "").split(".")[0] in HTTP_PACKAGES:
            raise missing_extra(exc.name or "fastapi", "serve", "hsgon serve") from None
        raise
    return serve_http


def make_server(config: RunConfig, options: ServeOptions, log: bool = False) -> Any:
    """A bound (not yet serving) ``serve_http.AgentServer``; every episode gets its own agent over the run's
    adapters. The run's models are built once here, so a bad model file fails now, not at the first episode."""
    from hsgon_local.agent.assembly import make_backend
    from hsgon_local.config.adapter_registry import BuildContext

    check_options(options)
    stack = http_stack()
    config = config.validated()
    encoder = LockedEncoder(config.text_encoder.build(BuildContext(seed=config.seed)))
    probe = make_backend(config, text_encoder=encoder)

    def make_robot() -> RobotAgent:
        return RobotAgent(config, text_encoder=encoder)

    return stack.AgentServer(options, EpisodeStore(options.max_episodes, make_robot), probe.describe(), log=log)
