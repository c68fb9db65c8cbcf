"""The cloud backend: GPT-4o (or any OpenAI-compatible server) as workspace LVLM and ranker.

The split follows VLFM: a small ``ChatClient`` owns the transport (the ``openai`` package,
retries with exponential backoff and jitter, ``Retry-After``, an optional on-disk response
cache, usage counters); the two adapters own the prompts and the parsing:

- ``OpenAIWorkspaceLVLM`` asks the paper's per-object question ("What is a workspace of the
  bread?") on the frame with only that object's box drawn, or, in ``batched`` mode, one
  question per frame with every box drawn and numbered and a JSON answer.
- ``OpenAIRanker`` sends the scene graph as the paper's dictionary and asks for the
  workspaces ranked by likelihood (JSON-schema structured output where the server has it).

``openai`` is imported lazily, so the core runs without it. The API key is read from the
environment (``OPENAI_API_KEY`` by default) and never appears in logs, results, exceptions
or cache files.
"""

from __future__ import annotations

import copy
import email.utils
import hashlib
import json
import logging
import os
import random
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hsgon_local.adapters.openai.urls import redact_url

from hsgon_local.ranking import prompts
from hsgon_local.ranking.rankers import nothing_to_rank
from hsgon_local.types import Candidate, Detection, Observation, Ranking
from hsgon_local.types.files import write_atomic
from hsgon_local.types.interfaces import BackendError, RankerError

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

log = logging.getLogger(__name__)

MISSING_PACKAGE = "the openai backend needs the openai package: pip install 'hsgon-local[openai]'"
DEFAULT_ENDPOINT = "https://api.openai.com/v1"
UNREACHABLE_HOLD_S = 30.0  # after a server could not be reached at all, calls within this time fail at once
RETRYABLE_STATUS = frozenset({408, 429, 500, 502, 503, 504})  # and any other 5xx
USAGE_KEYS = (
    "requests",
    "retries",
    "prompt_tokens",
    "completion_tokens",
    "cache_hits",
    "parse_failures",
    "request_seconds",
    "wait_seconds",
)


class OpenAIBackendError(BackendError):
    """The OpenAI-compatible server could not answer.

    ``fatal`` is True for errors that retrying or falling back cannot fix (a missing or
    rejected key, an unknown model or URL, a malformed request): the ranker lets these
    propagate instead of turning them into a RankerError, so a wrong key stops a run
    instead of silently turning it into a semantic-ranker run. ``status`` is the HTTP
    status, or None for connection errors and timeouts.
    """

    def __init__(self, message: str, *, status: int | None = None, fatal: bool = False) -> None:
        super().__init__(message)
        self.status = status
        self.fatal = fatal


def _import_openai() -> Any:
    try:
        import openai
    except ImportError:
        raise OpenAIBackendError(MISSING_PACKAGE, fatal=True) from None
    return openai


# ---------------------------------------------------------------- configuration


@dataclass
class OpenAIClientConfig:
    model: str = "gpt-4o"
    base_url: str | None = None  # None: the OPENAI_BASE_URL environment variable, else api.openai.com
    api_key_env: str = "OPENAI_API_KEY"  # the *name* of the variable holding the key; the key is never stored here
    timeout_s: float = 30.0
    max_retries: int = 3  # retries after the first attempt, on 429 / 5xx / connection errors / timeouts
    backoff_s: float = 1.0  # first backoff; doubles each retry, plus up to 25 % jitter
    cache_dir: str | Path | None = None  # on-disk response cache; None: off
    temperature: float = 0.0  # the paper's setting
    max_backoff_s: float = 60.0  # cap on one wait (Retry-After included)
    jitter_seed: int = 0  # seeds the jitter so runs (and tests) are deterministic
    max_tokens: int | None = None  # sent only when set

    def resolved_base_url(self) -> str | None:
        return self.base_url or os.environ.get("OPENAI_BASE_URL") or None


@dataclass
class ChatResult:
    text: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached: bool = False
    structured: bool = False  # the request that produced it carried response_format


# ---------------------------------------------------------------- the response cache


class ResponseCache:
    """Answers on disk, keyed by the sha256 of the canonical request JSON.

    A file holds the answer text and its usage only (no request, no headers, no key).
    Files are written atomically (temp file + rename), so a killed run never leaves a
    half-written entry; an unreadable entry counts as a miss and is overwritten.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    @staticmethod
    def key(request: dict[str, Any]) -> str:
        canonical = json.dumps(request, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()

    def path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        try:
            entry = json.loads(self.path(key).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(entry, dict) or entry.get("key") != key or not isinstance(entry.get("text"), str):
            return None
        return entry

    def put(self, key: str, entry: dict[str, Any]) -> None:
        write_atomic(self.path(key), json.dumps({"key": key, **entry}, sort_keys=True))


# ---------------------------------------------------------------- the client


class ChatClient:
    """One OpenAI-compatible chat endpoint with our own retry policy, cache and counters.

    The ``openai.OpenAI`` client is built with ``max_retries=0`` on the first request that
    misses the cache (so a fully cached rerun needs neither a key nor a network).
    ``sleep`` and ``clock`` are injectable so tests never wait.
    """

    def __init__(
        self,
        config: OpenAIClientConfig,
        *,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._openai = _import_openai()
        self.config = config
        self.base_url = config.resolved_base_url()
        self.cache = ResponseCache(config.cache_dir) if config.cache_dir else None
        self.structured_output: bool | None = None  # None: not known yet; False: the server refused response_format
        self._sleep = sleep
        self._clock = clock
        self._unreachable: tuple[float, str] | None = None  # (when, why) the server last could not be reached
        self._rng = random.Random(config.jitter_seed)
        self._client: Any = None
        self._secret: str | None = None
        self._usage = dict.fromkeys(USAGE_KEYS, 0.0)

    def __repr__(self) -> str:  # never the key
        return f"ChatClient(model={self.config.model!r}, base_url={self.base_url!r})"

    # ------------------------------------------------------------ accounting

    def count(self, key: str, amount: float = 1.0) -> None:
        self._usage[key] = self._usage.get(key, 0.0) + amount

    def pop_usage(self) -> dict[str, float]:
        usage, self._usage = self._usage, dict.fromkeys(USAGE_KEYS, 0.0)
        return usage

    # ------------------------------------------------------------ requests

    def complete(self, messages: list[dict[str, Any]], *, response_format: dict[str, Any] | None = None) -> ChatResult:
        """One chat completion: from the cache when it holds this exact request, else from the server.

        When ``response_format`` is given but the server answers 400/422 about it, the
        request is sent once more without it, and later calls leave it out.
        """
        if response_format is not None and self.structured_output is False:
            response_format = None
        try:
            return self._complete(messages, response_format)
        except OpenAIBackendError as exc:
            if response_format is None or not _mentions_response_format(exc):
                raise
            log.info("%s: the server refused response_format; asking again without it", self.config.model)
            self.structured_output = False
            return self._complete(messages, None)

    def _complete(self, messages: list[dict[str, Any]], response_format: dict[str, Any] | None) -> ChatResult:
        request: dict[str, Any] = {
            "model": self.config.model,
            "messages": messages,
            "temperature": self.config.temperature,
        }
        if response_format is not None:
            request["response_format"] = response_format
        if self.config.max_tokens is not None:
            request["max_tokens"] = self.config.max_tokens
        key = ResponseCache.key({"base_url": self.base_url or DEFAULT_ENDPOINT, **request})
        if self.cache is not None:
            entry = self.cache.get(key)
            if entry is not None:
                self.count("cache_hits")
                return ChatResult(entry["text"], cached=True, structured=response_format is not None)
        completion = self._send(request)
        text, prompt_tokens, completion_tokens = _answer_of(completion)
        self.count("prompt_tokens", prompt_tokens)
        self.count("completion_tokens", completion_tokens)
        if response_format is not None:
            self.structured_output = True
        if self.cache is not None:
            self.cache.put(
                key,
                {
                    "model": self.config.model,
                    "text": text,
                    "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens},
                    "created": time.time(),
                },
            )
        return ChatResult(text, prompt_tokens, completion_tokens, structured=response_format is not None)

    def _send(self, request: dict[str, Any]) -> Any:
        openai = self._openai
        client = self._get_client()
        unreachable = self._unreachable
        if unreachable is not None and self._clock() - unreachable[0] < UNREACHABLE_HOLD_S:
            # The server could not be reached at all a moment ago: say so at once instead of retrying for each call.
            since = self._clock() - unreachable[0]
            raise OpenAIBackendError(f"{unreachable[1]} (not retried: unreachable {since:.0f} s ago)")
        attempt = 0
        while True:
            self.count("requests")
            start = self._clock()
            try:
                return client.chat.completions.create(**request)
            except openai.APIStatusError as exc:
                status = int(exc.status_code)
                retryable = status in RETRYABLE_STATUS or status >= 500
                if not retryable:
                    raise self._fatal(status, exc) from None
                failure = OpenAIBackendError(
                    f"{self._where()} answered HTTP {status} after {attempt + 1} attempt(s): {self._detail(exc)}",
                    status=status,
                )
                retry_after = _retry_after(exc.response.headers)
            except openai.APITimeoutError:
                failure = OpenAIBackendError(
                    f"{self._where()} did not answer within {self.config.timeout_s:g} s ({attempt + 1} attempt(s))"
                )
                retry_after = None
            except openai.APIConnectionError as exc:
                failure = OpenAIBackendError(
                    f"could not connect to {self._where()} ({attempt + 1} attempt(s)): {self._redact(str(exc))}"
                )
                retry_after = None
            except (openai.APIResponseValidationError, ValueError) as exc:  # a 200 whose body is not JSON
                raise OpenAIBackendError(
                    f"{self._where()} answered with a body that is not a chat completion: {self._redact(str(exc))[:200]}"
                ) from None
            finally:
                self.count("request_seconds", self._clock() - start)
            if attempt >= self.config.max_retries:
                if "could not connect" in str(failure):
                    self._unreachable = (self._clock(), str(failure))
                raise failure
            delay = self._backoff(attempt, retry_after)
            attempt += 1
            self.count("retries")
            self.count("wait_seconds", delay)
            log.warning("%s; retry %d/%d in %.2f s", failure, attempt, self.config.max_retries, delay)
            self._sleep(delay)

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(self.config.max_backoff_s, retry_after)
        base = self.config.backoff_s * (2.0**attempt)
        return min(self.config.max_backoff_s, base * (1.0 + 0.25 * self._rng.random()))

    def _get_client(self) -> Any:
        if self._client is None:
            secret = os.environ.get(self.config.api_key_env, "").strip()
            if not secret:
                raise OpenAIBackendError(
                    f"the openai backend needs an API key and {self.config.api_key_env} is not set: "
                    f"export {self.config.api_key_env}=<your key> (a local OpenAI-compatible server accepts any value)",
                    fatal=True,
                )
            self._secret = secret
            self._client = self._openai.OpenAI(
                base_url=self.base_url,
                api_key=secret,
                timeout=self.config.timeout_s,
                max_retries=0,
            )
        return self._client

    def _fatal(self, status: int, exc: Exception) -> OpenAIBackendError:
        detail = self._detail(exc)
        if status == 401:
            message = (
                f"{self._where()} rejected the API key (HTTP 401): check the key in the {self.config.api_key_env} "
                f"environment variable (export {self.config.api_key_env}=<your key>); server said: {detail}"
            )
        elif status == 403:
            message = f"{self._where()} refused the request (HTTP 403: no access to {self.config.model!r}?): {detail}"
        elif status == 404:
            message = f"{self._where()} answered HTTP 404 (unknown model {self.config.model!r} or wrong base URL): {detail}"
        else:
            message = f"{self._where()} rejected the request (HTTP {status}): {detail}"
        return OpenAIBackendError(message, status=status, fatal=True)

    def _where(self) -> str:
        return f"the OpenAI-compatible server at {redact_url(self.base_url or DEFAULT_ENDPOINT)}"

    def _detail(self, exc: Exception) -> str:
        body = getattr(exc, "body", None)
        message = body.get("message") if isinstance(body, dict) else None
        return self._redact(str(message or exc))[:300]

    def _redact(self, text: str) -> str:
        if self._secret:
            text = text.replace(self._secret, "***")
        return re.sub(r"\bsk-[A-Za-z0-9_*\-]{3,}", "sk-***", text)


def _answer_of(completion: Any) -> tuple[str, int, int]:
    choices = getattr(completion, "choices", None) or []
    message = choices[0].message if choices else None
    text = (getattr(message, "content", None) or "") if message is not None else ""
    usage = getattr(completion, "usage", None)
    prompt_tokens = int(getattr(usage, "prompt_tokens", 0) or 0)
    completion_tokens = int(getattr(usage, "completion_tokens", 0) or 0)
    return text, prompt_tokens, completion_tokens


def _retry_after(headers: Any) -> float | None:
    """Seconds from ``Retry-After`` (seconds or an HTTP date) or ``retry-after-ms``; None when absent or unusable."""
    try:
        millis = headers.get("retry-after-ms")
        if millis is not None:
            return max(0.0, float(millis) / 1000.0)
        value = headers.get("retry-after")
        if value is None:
            return None
        try:
            return max(0.0, float(value))
        except ValueError:
            when = email.utils.parsedate_to_datetime(value)
            return max(0.0, when.timestamp() - time.time())
    except (TypeError, ValueError, OverflowError):
        return None


def _mentions_response_format(exc: OpenAIBackendError) -> bool:
    text = str(exc).lower()
    return exc.status in (400, 422) and ("response_format" in text or "json_schema" in text)


def strict_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """A copy of a JSON schema that OpenAI's ``strict`` structured outputs accept.

    Strict mode needs ``additionalProperties: false`` and every property required on every
    object, and rejects some keywords (string lengths): the schemas in ``prompts`` are
    written for any server, so they are adapted here rather than there.
    """
    schema = copy.deepcopy(schema)

    def visit(node: Any) -> None:
        if isinstance(node, dict):
            if node.get("type") == "object":
                node.setdefault("additionalProperties", False)
                node["required"] = list(node.get("properties", {}))
            if node.get("type") == "string":
                node.pop("maxLength", None)
                node.pop("minLength", None)
            for value in node.values():
                visit(value)
        elif isinstance(node, list):
            for value in node:
                visit(value)

    visit(schema)
    return schema


def json_schema_format(name: str, schema: dict[str, Any]) -> dict[str, Any]:
    return {"type": "json_schema", "json_schema": {"name": name, "schema": strict_schema(schema), "strict": True}}


def image_part(image: Any) -> dict[str, Any]:
    return {"type": "image_url", "image_url": {"url": prompts.png_data_url(image)}}


# ---------------------------------------------------------------- the workspace LVLM


class OpenAIWorkspaceLVLM:
    """WorkspaceLVLM over chat completions with images.

    ``per_object`` (the paper): one query per detection, the frame with only that box drawn
    and ``prompts.workspace_question(label)``. ``batched``: one query per frame, all boxes
    drawn and numbered, a JSON answer mapping box number to workspace. Objects whose answer
    is unusable are left out of the result and counted as ``parse_failures``. Server errors
    that survive the retries raise ``OpenAIBackendError`` (there is no fallback LVLM).
    """

    name = "openai"

    def __init__(
        self, config: OpenAIClientConfig | None = None, mode: str = "per_object", *, client: ChatClient | None = None
    ) -> None:
        if mode not in ("per_object", "batched"):
            raise ValueError(f"mode must be 'per_object' or 'batched', got {mode!r}")
        self.config = config or OpenAIClientConfig()
        self.mode = mode
        self.client = client or ChatClient(self.config)

    def pop_usage(self) -> dict[str, float]:
        return self.client.pop_usage()

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        if not detections:
            return {}
        if self.mode == "batched":
            return self._infer_batched(observation, detections)
        answers: dict[int, str] = {}
        for index, detection in enumerate(detections):
            image = prompts.draw_boxes(observation.rgb, [detection.box])
            messages = [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": prompts.workspace_question(detection.label)},
                        image_part(image),
                    ],
                }
            ]
            name = prompts.normalise_workspace_name(self.client.complete(messages).text)
            if name:
                answers[index] = name
            else:
                self.client.count("parse_failures")
        return answers

    def _infer_batched(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        image = prompts.draw_boxes(observation.rgb, [d.box for d in detections], numbered=True)
        messages = [
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": prompts.batched_workspace_question([d.label for d in detections])},
                    image_part(image),
                ],
            }
        ]
        schema = json_schema_format("workspaces", prompts.batched_workspace_schema(len(detections)))
        text = self.client.complete(messages, response_format=schema).text
        try:
            answers = prompts.parse_batched_answer(text, len(detections))
        except prompts.AnswerParseError:
            answers = {}
        self.client.count("parse_failures", len(detections) - len(answers))
        return answers


# ---------------------------------------------------------------- the ranker


class OpenAIRanker:
    """Ranker: the paper's HSG-ON-LLM query (docs/protocol.md section 5).

    The whole graph goes to the model as the paper's dictionary (workspaces with no objects
    included); the answer is restricted to its keys (JSON schema where the server supports
    it, the tolerant parser always); visited workspaces are skipped in the answer, as the
    paper does. Candidates the model does not name are not appended. An unusable answer,
    or a server error that survives the retries, raises ``RankerError``; fatal backend
    errors (missing or rejected key, unknown model) raise ``OpenAIBackendError``.
    """

    name = "llm"

    def __init__(
        self, config: OpenAIClientConfig | None = None, use_json_schema: bool = True, *, client: ChatClient | None = None,
        room_level: bool = True,
    ) -> None:
        self.config = config or OpenAIClientConfig()
        self.use_json_schema = use_json_schema
        self.client = client or ChatClient(self.config)
        self.room_level = room_level  # the room layer: the dictionary's room level with two rooms or more

    def pop_usage(self) -> dict[str, float]:
        return self.client.pop_usage()

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        graph_dict = graph.to_paper_dict()
        keys = list(graph_dict)
        unvisited = [ws_id for ws_id in graph.workspaces if ws_id not in visited]
        if not unvisited:
            return nothing_to_rank(self.name)
        # the paper's prompt (whole graph, visited workspaces as context) from the shared builder
        question = prompts.ranking_question(target, graph, style="paper", room_level=self.room_level)
        messages = [{"role": "system", "content": question.system}, {"role": "user", "content": question.user}]
        response_format = json_schema_format("ranking", prompts.ranking_schema(keys)) if self.use_json_schema else None
        try:
            result = self.client.complete(messages, response_format=response_format)
        except OpenAIBackendError as exc:
            if exc.fatal:
                raise
            raise RankerError(f"openai ranker: {exc}") from None
        info: dict[str, Any] = {
            "raw": result.text,
            "model": self.config.model,
            "cached": result.cached,
            "structured": result.structured,
            "keys_sent": len(keys),
        }
        try:
            ranked = prompts.parse_ranking(result.text, keys)
        except prompts.AnswerParseError as exc:
            self.client.count("parse_failures")
            raise RankerError(f"openai ranker: {exc}") from None
        skipped = [ws_id for ws_id in ranked if ws_id in visited]
        chosen = [ws_id for ws_id in ranked if ws_id not in visited]
        if not chosen:
            raise RankerError(f"openai ranker: the answer names only visited workspaces {skipped}")
        info.update(ranked=ranked, skipped_visited=skipped)
        candidates = []
        for rank, ws_id in enumerate(chosen):
            node = graph.workspaces[ws_id]
            candidates.append(Candidate(ws_id, node.name, 1.0 / (rank + 1), node.position))
        return Ranking(candidates, self.name, info=info)


# ---------------------------------------------------------------- wiring


def make_openai_backend_parts(config: OpenAIClientConfig | None = None, lvlm_mode: str = "per_object") -> dict[str, object]:
    """The roles this backend fills: ``{"lvlm": OpenAIWorkspaceLVLM, "ranker": OpenAIRanker}``.

    Each adapter gets its own ChatClient, so each one's ``pop_usage()`` reports its own calls.
    """
    config = config or OpenAIClientConfig()
    return {"lvlm": OpenAIWorkspaceLVLM(config, lvlm_mode), "ranker": OpenAIRanker(config)}
