"""A scripted OpenAI-compatible chat server on loopback, standard library only, for adapter tests.

``FakeOpenAIServer`` listens on 127.0.0.1 at a free port, answers ``POST /v1/chat/completions``
from a per-test script of responses (status, headers, body, optional delay), and records every
request it receives (path, headers, JSON body). When the script runs out it answers 500 with
``"fake server: no scripted response left"`` so a test that sends too many requests fails loudly.

    with FakeOpenAIServer() as server:
        server.script(reply("countertop"), error(429, headers={"Retry-After": "2"}))
        client = openai.OpenAI(base_url=server.base_url, api_key="x")
"""

from __future__ import annotations

import json
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

CHAT_PATH = "/v1/chat/completions"


@dataclass
class Scripted:
    """One scripted answer. ``body`` is JSON-encoded unless it is already ``str``/``bytes``."""

    status: int = 200
    body: Any = None
    headers: dict[str, str] = field(default_factory=dict)
    delay: float = 0.0  # seconds to wait before answering (a hang, when longer than the client's timeout)


@dataclass
class RecordedRequest:
    path: str
    headers: dict[str, str]  # lower-cased names
    raw: bytes

    @property
    def body(self) -> dict:
        return json.loads(self.raw)


def completion_body(text: str | None, prompt_tokens: int = 11, completion_tokens: int = 3, model: str = "gpt-4o") -> dict:
    """A chat.completion object as the OpenAI API returns it."""
    return {
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "created": 1700000000,
        "model": model,
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop", "logprobs": None}
        ],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "total_tokens": prompt_tokens + completion_tokens,
        },
    }


def reply(text: str | None, prompt_tokens: int = 11, completion_tokens: int = 3, delay: float = 0.0) -> Scripted:
    return Scripted(200, completion_body(text, prompt_tokens, completion_tokens), delay=delay)


def error(status: int, message: str = "error", headers: dict[str, str] | None = None, delay: float = 0.0) -> Scripted:
    body = {"error": {"message": message, "type": "invalid_request_error", "param": None, "code": None}}
    return Scripted(status, body, dict(headers or {}), delay)


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        pass  # keep test output clean

    def do_POST(self) -> None:  # noqa: N802 - http.server's naming
        length = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(length)
        owner = self.server.owner
        owner._record(RecordedRequest(self.path, {k.lower(): v for k, v in self.headers.items()}, raw))
        if self.path != CHAT_PATH:
            answer = error(404, f"fake server: unknown path {self.path}")
        else:
            answer = owner._next(raw)
        if answer.delay and owner._stopping.wait(answer.delay):
            return  # shutting down: drop the connection
        body = answer.body
        data = body if isinstance(body, bytes) else body.encode() if isinstance(body, str) else json.dumps(body).encode()
        try:
            self.send_response(answer.status)
            headers = {"Content-Type": "application/json", **answer.headers}
            for name, value in headers.items():
                self.send_header(name, value)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client gave up (timeout): that is what the test wanted


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    owner: FakeOpenAIServer

    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # a client that hung up mid-answer is expected in timeout tests


class FakeOpenAIServer:
    """Start with ``start()`` or a ``with`` block; ``base_url`` is ``http://127.0.0.1:PORT/v1``."""

    def __init__(self) -> None:
        self._server = _Server(("127.0.0.1", 0), _Handler)
        self._server.owner = self
        self._lock = threading.Lock()
        self._script: deque[Scripted] = deque()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self.requests: list[RecordedRequest] = []
        # Answers requests once the script is used up (a whole episode asks more than a test can list).
        self.responder: Callable[[dict], Scripted] | None = None

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def script(self, *answers: Scripted) -> FakeOpenAIServer:
        """Append answers, served in order, one per request."""
        with self._lock:
            self._script.extend(answers)
        return self

    @property
    def remaining(self) -> int:
        with self._lock:
            return len(self._script)

    @property
    def bodies(self) -> list[dict]:
        return [r.body for r in self.requests]

    def _record(self, request: RecordedRequest) -> None:
        with self._lock:
            self.requests.append(request)

    def _next(self, body: bytes = b"") -> Scripted:
        with self._lock:
            if self._script:
                return self._script.popleft()
        if self.responder is not None:
            return self.responder(json.loads(body))
        return error(500, "fake server: no scripted response left")

    def start(self) -> FakeOpenAIServer:
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2)

    def __enter__(self) -> FakeOpenAIServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
