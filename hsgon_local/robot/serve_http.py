"""The HTTP side of ``hsgon serve``: a FastAPI application under uvicorn's h11 protocol (the ``serve`` extra).

FastAPI rather than bare Starlette because the request schemas below are pydantic models: a field of the
wrong type is refused (422, naming it) before any episode slot is held, and the same models are the OpenAPI
schema at ``/openapi.json`` that robot integrators generate clients from. Outermost first:

- ``guarded_protocol``: uvicorn's h11 protocol with what uvicorn lacks (its issue #157, no request deadline):
  a whole request (head and body) must arrive within ``--request-timeout`` of the connection being ready for it
  (408 otherwise), and at the ``--max-connections`` cap the connection that has waited longest for its request
  is dropped (408) to make room, so slow clients can never lock out a quick one (503 only when every
  connection is a request being served); a client that stops reading its answer is dropped after a deadline.
  What h11 itself can't parse gets a JSON 400 (431: a head over ``MAX_HEAD_BYTES``) from here, before any
  application code. Every answer given before the request was whole closes lingering (no reset).
- ``Guard`` (ASGI): the token first, then the HTTP version, the request-target and header caps and the body's
  framing and size, each refused as JSON before a byte of the body is read; and a last catch that turns an
  error in our own code into a JSON 500 (the service goes on).
- the FastAPI application: the routes, and every error it raises (404, 405, 415, 422, ...) as JSON
  ``{"error": message, "field": name}``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import socket
import sys
import warnings
from http import HTTPStatus
from typing import Annotated, Any, Literal

import h11
import python_multipart  # noqa: F401 - Starlette's form parser: imported here so its absence fails at start
import uvicorn
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from PIL import Image
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from hsgon_local.robot.agent import (
    GRID_SIZE_RANGE_M,
    MAX_COORDINATE_M,
    MAX_FREE_SPACE_POINTS,
    MAX_TARGET_CHARS,
    RobotInputError,
    as_target,
    decode_png,
)
from hsgon_local.robot.service import EpisodeStore, RequestError, ServeOptions, field_of, finite_json
from hsgon_local.types.errors import UserError
from hsgon_local.types.protocol import SETTINGS

# decode_png refuses any image over MAX_SIDE from its header; Pillow's warning about the same would be stderr noise
warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)

MAX_HEAD_BYTES = 16 * 1024  # request line and headers together (h11's own default, stated here)
MAX_HEADERS = 100  # the standard library's http.client cap
MAX_TARGET_BYTES = 8 * 1024  # the request line's path and query
BODY_METHODS = ("POST",)  # the only method any route reads a body with: it must say how long the body is
LINGER_S = 5.0  # after an answer sent before the request was whole, what the client still sends is read and
# dropped this long, so the answer isn't lost to a reset (at 10 MB/s, a whole --max-body-mb 32 body)
KEEP_ALIVE_S = 5  # an idle connection between requests is closed after this (uvicorn's default)
PARTS = ("rgb", "depth", "meta")
MAX_PARTS = 8  # parsed at most (so an unknown or repeated part can be named); more: refused by the parser
JSON_TYPES = ("application/json",)


# ---------------------------------------------------------------- schemas (requests are validated against these)


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
Point = Annotated[list[Coordinate], Field(min_length=2, max_length=2, description="[x, z] in metres")]
FreeSpace = Annotated[list[Point], Field(min_length=1, max_length=MAX_FREE_SPACE_POINTS,
                                         description="reachable grid points [[x, z], ...], grid_size apart")]
GridSize = Annotated[float, Field(allow_inf_nan=False, ge=GRID_SIZE_RANGE_M[0], le=GRID_SIZE_RANGE_M[1],
                                  description="metres between free-space points")]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class EpisodeStart(_Schema):
    """``POST /episodes``: what to find, and optionally the free-space map (else it comes with the first frame)."""

    target: Annotated[str, Field(min_length=1, max_length=MAX_TARGET_CHARS, description="the object, e.g. mug")]
    setting: Literal[tuple(SETTINGS)] | None = None  # type: ignore[valid-type] # the run's setting when absent
    seed: Annotated[int, Field(ge=0, lt=2**32)] = 0
    free_space: FreeSpace | None = None
    grid_size: GridSize = 0.25

    @field_validator("target")
    @classmethod
    def _named(cls, target: str) -> str:
        return as_target(target)  # the library's own rule (not blank)


class PoseIn(_Schema):
    """The agent's pose: metres in the map frame (y up), yaw and horizon in degrees."""

    x: Coordinate
    y: Coordinate
    z: Coordinate
    yaw: Finite = 0.0
    horizon: Finite = 0.0


class IntrinsicsIn(_Schema):
    """The camera: image size and vertical field of view (or fy, the focal length in pixels)."""

    width: int
    height: int
    vfov_deg: Finite | None = None
    fy: Finite | None = None


class ObservationMeta(_Schema):
    """The ``meta`` part of ``POST /episodes/{id}/observations`` (JSON)."""

    pose: PoseIn
    intrinsics: IntrinsicsIn
    free_space: FreeSpace | None = Field(None, description="a new free-space map (the first one starts the episode)")
    grid_size: GridSize | None = None
    blocked: bool | None = Field(None, description="true: the last navigate_to goal was not reached")


class ErrorBody(BaseModel):
    error: str
    field: str | None


class Health(BaseModel):
    status: Literal["ok"]
    episodes: int
    max_episodes: int
    config: dict[str, Any]


class EpisodeOpened(BaseModel):
    id: str


class EpisodeClosed(BaseModel):
    id: str
    closed: bool


class ActionOut(BaseModel):
    """``rotate`` (degrees; positive = yaw grows) or ``navigate_to`` (point, then face look_at)."""

    action: Literal["rotate", "navigate_to"]
    degrees: float | None = None
    point: list[float] | None = None
    look_at: list[float] | None = None
    goal: Literal["workspace", "object", "explore"] | None = None
    node_id: str | None = None
    node_name: str | None = None
    path: list[list[float]] | None = Field(None, description="the planned way [[x, z], ...] (only without a given map)")
    frame: int


def _errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {status: {"model": ErrorBody, "description": HTTPStatus(status).phrase} for status in statuses}


EPISODE_BODY = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/EpisodeStart"}}}}}
OBSERVATION_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"type": "object", "required": list(PARTS), "properties": {
        "rgb": {"type": "string", "format": "binary", "description": "8-bit RGB PNG"},
        "depth": {"type": "string", "format": "binary", "description": "16-bit greyscale PNG in millimetres (0: none)"},
        "meta": {"$ref": "#/components/schemas/ObservationMeta"}}},
    "encoding": {"meta": {"contentType": "application/json"}}}}}}


# ---------------------------------------------------------------- answers


class JsonAnswer(JSONResponse):
    """Every answer: sorted keys, no NaN (null instead), one line."""

    def render(self, content: Any) -> bytes:
        return (json.dumps(finite_json(content), sort_keys=True, allow_nan=False) + "\n").encode()


def error_answer(status: int, message: str, field: str | None, headers: dict[str, str] | None = None) -> JsonAnswer:
    return JsonAnswer({"error": message[:900], "field": field}, status_code=status, headers=headers)


def _closing(status: int, message: str, field: str | None) -> JsonAnswer:
    """A refusal sent before the body is read: the connection closes after it (the body would be unframed)."""
    return error_answer(status, message, field, {"Connection": "close"})


def _validation_answer(errors: list[Any]) -> JsonAnswer:
    """The first schema error, naming the field as the request wrote it (``target``, ``meta.pose.x``)."""
    first = errors[0]
    loc = [str(part) for part in first.get("loc", ())]
    root = loc[0] if loc and loc[0] in ("body", "meta") else "body"
    path = loc[1:] if loc and loc[0] == "body" else loc
    field = ".".join(path) or root
    kind = first.get("type", "")
    if kind == "json_invalid":
        detail = (first.get("ctx") or {}).get("error") or first.get("msg", "")
        return error_answer(400, f"{root} is not valid JSON ({str(detail)[:120]})", root)
    if kind in ("model_attributes_type", "model_type", "dict_type") and field == root:
        return error_answer(422, f"{root} must be a JSON object (see /openapi.json)", root)
    if kind == "extra_forbidden":
        return error_answer(422, f"{field} is not a field here (see /openapi.json)", field)
    if kind == "missing":
        if field == root:
            return error_answer(422, f"{root} is missing: send a JSON object (see /openapi.json)", root)
        return error_answer(422, f"missing field {field}", field)
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return error_answer(422, f"{field}: {first.get('msg', 'invalid')}{more}", field)


def _http_error_answer(request: Request, exc: HTTPException) -> JsonAnswer:
    if exc.status_code == 404:
        return error_answer(404, f"no such path {request.url.path[:100]}; see GET /health and /openapi.json", "path")
    if exc.status_code == 405:
        allowed = (exc.headers or {}).get("Allow", "")
        return error_answer(405, f"{request.method[:20]} is not served at {request.url.path[:100]}; use {allowed}",
                            "method", {"Allow": allowed})
    return error_answer(exc.status_code, str(exc.detail)[:300], "body")


def _install_error_answers(app: FastAPI) -> None:
    def request_error(request: Request, exc: Exception) -> JsonAnswer:
        assert isinstance(exc, RequestError)
        return error_answer(exc.status, str(exc), exc.field)

    def robot_input(request: Request, exc: Exception) -> JsonAnswer:
        return error_answer(400, str(exc), field_of(str(exc)))

    def user_error(request: Request, exc: Exception) -> JsonAnswer:
        return error_answer(422, str(exc), None)

    def validation(request: Request, exc: Exception) -> JsonAnswer:
        assert isinstance(exc, RequestValidationError)
        return _validation_answer(list(exc.errors()))

    def http_error(request: Request, exc: Exception) -> JsonAnswer:
        assert isinstance(exc, HTTPException)
        return _http_error_answer(request, exc)

    def internal(request: Request, exc: Exception) -> JsonAnswer:
        return error_answer(500, f"internal error ({type(exc).__name__}); the request was not served", None)

    app.add_exception_handler(RequestError, request_error)
    app.add_exception_handler(RobotInputError, robot_input)
    app.add_exception_handler(UserError, user_error)
    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(HTTPException, http_error)
    app.add_exception_handler(Exception, internal)  # answered here, then logged once by Guard


# ---------------------------------------------------------------- the application


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def _check_json(request: Request) -> None:
    """``POST /episodes`` takes JSON: no Content-Type (read as JSON) or application/json."""
    kind = _media_type(request)
    if kind and kind not in JSON_TYPES and not kind.endswith("+json"):
        raise RequestError(415, f"the body must be JSON (Content-Type: application/json), got {kind[:60]}",
                           "Content-Type")


async def _observation_parts(request: Request, max_body: int) -> dict[str, bytes]:
    if _media_type(request) != "multipart/form-data":
        raise RequestError(415, "observations must be multipart/form-data with parts rgb, depth and meta",
                           "Content-Type")
    form = await request.form(max_files=MAX_PARTS, max_fields=MAX_PARTS, max_part_size=max_body)
    try:
        unknown = sorted(set(form.keys()) - set(PARTS))
        if unknown:
            raise RequestError(400, f"unknown part(s) {', '.join(unknown)[:200]}; parts: {', '.join(PARTS)}",
                               unknown[0][:80])
        repeated = [name for name in PARTS if len(form.getlist(name)) > 1]
        if repeated:
            raise RequestError(400, f"part {repeated[0]} is given more than once", repeated[0])
        missing = [name for name in PARTS if name not in form]
        if missing:
            raise RequestError(400, f"missing part(s) {', '.join(missing)} (multipart: rgb PNG, depth 16-bit PNG in "
                               "mm, meta JSON)", missing[0])
        parts: dict[str, bytes] = {}
        for name in PARTS:
            value = form[name]
            parts[name] = await value.read() if isinstance(value, UploadFile) else value.encode("utf-8")
        return parts
    finally:
        await form.close()


def validated(schema: type[_Schema], data: bytes, root: str) -> Any:
    """JSON bytes checked against ``schema`` in one pass (pydantic's own parser: bounded nesting, no NaN)."""
    try:
        return schema.model_validate_json(data)
    except ValidationError as exc:
        raise RequestValidationError([{**error, "loc": (root, *error["loc"])} for error in exc.errors()]) from None


# Parsing, validation and decoding run in worker threads (run_in_threadpool): a 30 MB body is seconds of work
# that would otherwise stall every other connection's answers, /health's included.


def _open(store: EpisodeStore, body: bytes) -> str:
    return store.open(validated(EpisodeStart, body, "body").model_dump())


def _observe(store: EpisodeStore, episode_id: str, parts: dict[str, bytes]) -> dict[str, Any]:
    meta = validated(ObservationMeta, parts["meta"], "meta").model_dump(exclude_none=True)  # as sent: vfov_deg or fy
    rgb = decode_png(parts["rgb"], "rgb", depth=False)
    depth = decode_png(parts["depth"], "depth", depth=True)
    return store.get(episode_id).step(rgb, depth, meta)


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hsgon-local")
    except PackageNotFoundError:
        return "0+unknown"


def make_app(store: EpisodeStore, options: ServeOptions, describe: dict[str, Any]) -> FastAPI:
    """The routes over ``store``; what the request's framing needs is checked outside, by ``Guard``."""
    app = FastAPI(title="hsgon serve", version=_package_version(), docs_url=None, redoc_url=None, redirect_slashes=False,
                  default_response_class=JsonAnswer, responses=_errors(400, 401, 404, 405, 408, 411, 413, 422, 431))
    _install_error_answers(app)

    @app.get("/health", response_model=Health)
    async def health() -> dict[str, Any]:  # async: answered on the event loop, never queued behind agent threads
        return {"status": "ok", "episodes": len(store), "max_episodes": store.cap, "config": describe}

    @app.post("/episodes", status_code=201, response_model=EpisodeOpened, responses=_errors(415, 429),
              openapi_extra=EPISODE_BODY)
    async def open_episode(request: Request) -> JsonAnswer:
        _check_json(request)
        body = await request.body()
        return JsonAnswer({"id": await run_in_threadpool(_open, store, body)}, status_code=201)

    @app.post("/episodes/{episode_id}/observations", response_model=ActionOut, response_model_exclude_unset=True,
              responses=_errors(415), openapi_extra=OBSERVATION_BODY)
    async def observe(episode_id: str, request: Request) -> JsonAnswer:
        store.get(episode_id)  # an unknown episode is refused before its body is read
        parts = await _observation_parts(request, options.max_body_bytes)
        return JsonAnswer(await run_in_threadpool(_observe, store, episode_id, parts))

    @app.get("/episodes/{episode_id}/graph", response_model=dict[str, Any])
    def graph(episode_id: str) -> dict[str, Any]:
        return store.get(episode_id).graph()

    @app.get("/episodes/{episode_id}/timings", response_model=dict[str, Any])
    def timings(episode_id: str) -> dict[str, Any]:
        return store.get(episode_id).timings()

    @app.delete("/episodes/{episode_id}", response_model=EpisodeClosed)
    def close_episode(episode_id: str) -> dict[str, Any]:
        store.close(episode_id)
        return {"id": episode_id, "closed": True}

    def openapi() -> dict[str, Any]:
        """FastAPI's schema, plus the request schemas the routes validate themselves (in worker threads)."""
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in (EpisodeStart, ObservationMeta):
                model_schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(model_schema.pop("$defs", {}))
                components[model.__name__] = model_schema
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


# ---------------------------------------------------------------- the guard in front of the application


class Guard:
    """What every request passes before routing, each refusal JSON and closing the connection (its body unread)."""

    def __init__(self, app: ASGIApp, options: ServeOptions) -> None:
        self.app, self.options = app, options
        self._token = options.token.encode("ascii") if options.token else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            refusal = self.refusal(scope)
            if refusal is not None:
                await refusal(scope, receive, send_tracked)
                return
            await self.app(scope, receive, send_tracked)
        except ClientDisconnect:
            return  # the client went (or its deadline closed it): nobody to answer
        except Exception as exc:  # noqa: BLE001 - one bad request never stops the service
            sys.stderr.write(f"hsgon serve: internal error on {scope.get('method', '?')[:20]} "
                             f"{scope.get('path', '')[:100]}: {type(exc).__name__}: {str(exc)[:300]}\n")
            if not started:
                await error_answer(500, f"internal error ({type(exc).__name__}); the request was not served",
                                   None)(scope, receive, send)

    def refusal(self, scope: Scope) -> JsonAnswer | None:
        headers: list[tuple[bytes, bytes]] = scope["headers"]
        if self._token is not None and not self._authorised(headers):
            return _closing(401, "missing or wrong token: send 'Authorization: Bearer <token>'", "Authorization")
        if scope["http_version"] not in ("1.0", "1.1"):
            return _closing(505, f"HTTP/{scope['http_version'][:8]} is not served; use HTTP/1.1", None)
        target = len(scope.get("raw_path", b"")) + len(scope.get("query_string", b""))
        if target > MAX_TARGET_BYTES:
            return _closing(414, f"the request target is {target} bytes, more than {MAX_TARGET_BYTES}", "path")
        if len(headers) > MAX_HEADERS:
            return _closing(431, f"{len(headers)} headers, more than {MAX_HEADERS}", "headers")
        if sum(len(name) + len(value) + 4 for name, value in headers) > MAX_HEAD_BYTES:
            return _closing(431, f"the headers are larger than {MAX_HEAD_BYTES} bytes", "headers")
        return self._body_refusal(scope["method"], headers)

    def _authorised(self, headers: list[tuple[bytes, bytes]]) -> bool:
        given = b""
        for name, value in headers:
            if name == b"authorization" and value.startswith(b"Bearer "):
                given = value[7:]
                break
            if name == b"x-hsgon-token":
                given = value
        return self._token is not None and hmac.compare_digest(given, self._token)

    def _body_refusal(self, method: str, headers: list[tuple[bytes, bytes]]) -> JsonAnswer | None:
        """The body's framing and size, from its headers alone (h11 already refused conflicting lengths)."""
        if any(name == b"transfer-encoding" for name, _ in headers):
            return _closing(411, "chunked bodies are not accepted: send Content-Length", "Content-Length")
        length = next((value for name, value in headers if name == b"content-length"), None)
        if length is None:
            if method in BODY_METHODS:
                return _closing(411, "a body needs a Content-Length header", "Content-Length")
            return None
        size = int(length)  # h11 has checked it is a whole number
        if size > self.options.max_body_bytes:
            return _closing(413, f"the body is {size} bytes, more than the {self.options.max_body_bytes}-byte limit "
                            "(--max-body-mb)", "Content-Length")
        return None


# ---------------------------------------------------------------- the protocol: deadlines and the connection cap


def _raw_answer(status: int, message: str, field: str | None) -> bytes:
    """A whole closing JSON answer as bytes, for the protocol level where no application runs."""
    body = json.dumps({"error": message, "field": field}, sort_keys=True).encode() + b"\n"
    return (f"HTTP/1.1 {status} {HTTPStatus(status).phrase}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n\r\n").encode() + body


class _LingeringTransport:
    """The transport uvicorn's request cycles write to: its ``close`` goes through ``protocol.close_gently``,
    so an answer sent before the body was read (401, 411, 413, ...) is not lost to a reset."""

    def __init__(self, transport: asyncio.Transport, protocol: Any) -> None:
        self._transport, self._protocol = transport, protocol

    def close(self) -> None:
        self._protocol.close_gently()

    def is_closing(self) -> bool:
        return self._protocol.lingering or self._transport.is_closing()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


def guarded_protocol(options: ServeOptions) -> type[H11Protocol]:
    """uvicorn's h11 protocol with a per-request deadline, an evicting connection cap and JSON parse errors."""
    timeout, cap = options.request_timeout_s, options.max_connections

    class GuardedH11Protocol(H11Protocol):
        _timer: asyncio.TimerHandle | None = None
        _ready_at = 0.0  # when the connection became ready for its current request (opened, or last answered)
        lingering = False  # answered and half-closed: what the client still sends is read and dropped

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._raw = transport
            self.transport = _LingeringTransport(transport, self)  # type: ignore[assignment]
            self._arm()
            self._make_room()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if not self.lingering:
                super().data_received(data)

        def eof_received(self) -> None:
            """The client stopped sending: a body cut short is answered (its write side may still read)."""
            if self.conn.their_state is h11.SEND_BODY and self.awaiting_request():
                length = dict(self.headers or []).get(b"content-length", b"?").decode("latin-1")
                self.refuse(408, f"the body ended before the {length[:20]} bytes its Content-Length announced",
                            "Content-Length")
            # returning None: the transport closes once what was written is sent

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request's deadline starts now

        def send_400_response(self, msg: str) -> None:
            """What h11 refused to parse (a broken request line, conflicting Content-Length, a head too big)."""
            if len(self.conn.trailing_data[0]) > MAX_HEAD_BYTES:
                self.refuse(431, f"the request head is larger than {MAX_HEAD_BYTES} bytes")
            else:
                self.refuse(400, "malformed HTTP request (its request line, a header, or its framing such as two "
                                 "different Content-Length headers)")

        def live(self) -> bool:
            return not self.transport.is_closing()

        def answering(self) -> bool:
            return self.cycle is not None and self.cycle.response_started and not self.cycle.response_complete

        def awaiting_request(self) -> bool:
            """True while the request has not arrived whole and no answer is being written."""
            return self.live() and self.conn.their_state in (h11.IDLE, h11.SEND_BODY) and not self.answering()

        def refuse(self, status: int, message: str, field: str | None = None) -> None:
            """Answer (unless half an answer is out already) and close without a reset: the write side at once,
            the read side once the client has stopped sending or after LINGER_S. An application waiting for
            this request's body sees a disconnect."""
            if not self.live():
                return
            if self.cycle is not None and not self.cycle.response_complete:
                answering = self.answering()
                self.cycle.disconnected = True  # nothing more from the application reaches this connection
                self.cycle.message_event.set()
                if answering:
                    self._raw.close()
                    return
            self._raw.write(_raw_answer(status, message, field))
            self._linger()

        def close_gently(self) -> None:
            """uvicorn closing after an answer: linger if the client may still be sending its body."""
            if self.lingering or self._raw.is_closing():
                return
            if self.conn.their_state is h11.SEND_BODY:
                self._linger()
            else:
                self._raw.close()

        def _linger(self) -> None:
            self.lingering = True
            self._disarm()
            if not self._raw.can_write_eof():
                self._raw.close()
                return
            self._raw.write_eof()
            self.flow.resume_reading()
            self._timer = self.loop.call_later(LINGER_S, self._raw.close)

        def _arm(self) -> None:
            self._disarm()
            self._ready_at = self.loop.time()
            self._timer = self.loop.call_later(timeout, self._expire)

        def _disarm(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

        def _expire(self) -> None:
            self._timer = None
            if not self.live():
                return
            if self.awaiting_request():
                self.refuse(408, f"the request did not arrive whole within {timeout:g} s (--request-timeout)")
            elif self.flow.write_paused:
                self._raw.abort()  # a client that doesn't read its answer: close() would wait for it forever
            else:
                self._timer = self.loop.call_later(timeout, self._expire)  # the agent is working on it: no limit

        def _make_room(self) -> None:
            live = [c for c in self.connections if isinstance(c, GuardedH11Protocol) and c.live()]
            if len(live) <= cap:
                return
            waiting = [c for c in live if c is not self and c.awaiting_request()]
            if waiting:
                oldest = min(waiting, key=lambda c: c._ready_at)
                oldest.refuse(408, f"dropped to make room: no whole request in {self.loop.time() - oldest._ready_at:.0f}"
                                   f" s while the server is at its {cap}-connection cap (--max-connections)")
            else:
                self.refuse(503, f"{cap} requests are being served at once (--max-connections): retry shortly")

    return GuardedH11Protocol


# ---------------------------------------------------------------- the server


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    return socket.create_server((host, port), family=family, backlog=128)


def _configure_logs(log: bool) -> None:
    """uvicorn's messages as one line each on stderr; request lines only with ``--log``."""
    import logging

    for name, level in (("uvicorn.error", logging.INFO if log else logging.ERROR),
                        ("uvicorn.access", logging.INFO if log else logging.ERROR)):
        logger = logging.getLogger(name)
        logger.setLevel(level)
        logger.propagate = False
        if not any(getattr(handler, "hsgon", False) for handler in logger.handlers):
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("hsgon serve: %(message)s"))
            handler.hsgon = True  # type: ignore[attr-defined]
            logger.addHandler(handler)


class AgentServer:
    """The application under uvicorn on a socket bound now (so a taken port fails before serving)."""

    def __init__(self, options: ServeOptions, store: EpisodeStore, describe: dict[str, Any], log: bool = False) -> None:
        self.options, self.episodes = options, store
        self.app = make_app(store, options, describe)
        self.socket = _listen(options.host, options.port)
        self.server_address: tuple[str, int] = self.socket.getsockname()[:2]
        _configure_logs(log)
        config = uvicorn.Config(
            Guard(self.app, options), http=guarded_protocol(options), ws="none", lifespan="off", interface="asgi3",
            loop="asyncio", log_config=None, access_log=log, proxy_headers=False, server_header=False,
            timeout_keep_alive=KEEP_ALIVE_S, timeout_graceful_shutdown=5, h11_max_incomplete_event_size=MAX_HEAD_BYTES)
        self._server = uvicorn.Server(config)

    def serve_forever(self) -> None:
        """Serves until ``shutdown`` (from another thread) or, in the main thread, Ctrl-C / SIGTERM."""
        self._server.run(sockets=[self.socket])

    def shutdown(self) -> None:
        self._server.should_exit = True

    def server_close(self) -> None:
        self.socket.close()
