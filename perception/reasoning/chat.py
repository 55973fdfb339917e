"""A language-model backend over the OpenAI chat-completions protocol (stdlib HTTP only).

Works with any server that speaks ``POST {base_url}/chat/completions``: OpenAI (GPT-4o-mini), a
local Ollama, vLLM or llama.cpp server. Each stage query becomes one request: a system message
describing the task and the reply's schema, and a user message with the goal, its main and sub
categories, the GSSL JSON (``perception.gssl_json``), the ids to score and the frontier per
direction; ``temperature`` 0.

Replies are bounded and structured: each request carries ``max_tokens`` (by default sized to its
reply: ``reply_tokens``) and the reply's JSON Schema as ``response_format`` ``json_schema``
(``decision_schema``: the ids to score, the modes, the directions and the ids a target may be). A
server that refuses ``json_schema`` (HTTP 400 or 422, or a 5xx naming ``response_format``) is
asked again in the next format that it accepts, and gets that one from then on (recorded in
``stats()``): ``json_object`` with the schema beside it (llama-cpp-python's server constrains its
reply with it), then plain ``json_object``.

The reply is validated strictly: a JSON object whose ``scores`` maps every unscored entity id to a
number in [0, 1], ``mode`` in MODES, ``direction`` in DIRECTIONS and ``target`` an entity id or
null; in find mode ``target`` must name a main or sub entity that is present (not rejected). A
reply the server cut at ``max_tokens`` (``finish_reason`` "length") is invalid for that reason. In
the Decision, suppressed rows get 0 and already-scored rows keep their score, as in ``prior``.

The queries of one ``decide`` call are in flight together, ``concurrency`` at a time, each with
its own retries: HTTP errors (5xx), timeouts, connection errors and invalid replies are retried
after ``backoff * 2**k`` seconds, a rate limit (429) after its ``Retry-After`` seconds when it
gives them (at most ``MAX_RETRY_AFTER``); after ``1 + retries`` failed attempts the ``fallback``
prior answers, its Decision flagged ``fallback="chat: <reason>"``. Each query's answer depends on
the query alone, never on which request finished first. Goal parsing is the fallback prior's (a
goal's categories must be the vocabulary's, and the GSSL's MAIN and SUB kinds come from them
before any entity exists). Judge mode: with ``judge_with_images`` the scan frames go to the model
as PNG data URLs (the vision message format) and it answers ``{"confirmed": bool}``; otherwise
the fallback's judge answers.

Valid replies are cached by the sha256 of the model and the messages: in memory, and appended to
the JSONL file ``cache_path`` (read back on start) when given. ``stats()`` counts the requests,
valid replies, cache hits, fallbacks and failed attempts by reason, with the latency of each
answered request. The API key is read from the environment variable ``api_key_env`` at each
request and sent as ``Authorization: Bearer``; it is never stored on the object, logged, cached,
counted or put into a Decision. No key set: no header (local servers).
"""

from __future__ import annotations

import base64
import collections
import concurrent.futures
import dataclasses
import email.utils
import functools
import hashlib
import http.client
import json
import math
import os
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from eval.world.scenes.vocabulary import CATEGORIES

from ..gssl_json import parse_id
from .prior import PriorReasoner
from .types import DIRECTIONS, MODES, Decision, JudgeRequest, StageQuery, Verdict

__all__ = ["SYSTEM_PROMPT", "JUDGE_PROMPT", "ChatError", "ChatReasoner", "decision_schema",
           "reply_tokens", "MAX_RETRY_AFTER"]

SYSTEM_PROMPT = (
    "You are the high-level reasoning module of a robot searching a house for an object (the "
    "goal). You receive the goal and the robot's memory of the objects it has seen: a JSON list of "
    "entities, each with an id, a caption (its category), its position relative to the robot, "
    "whether it was explored, its exploration_score (null while not yet scored) and cls_type "
    "(main: the goal's category, sub: a related object, node: any other, rejected: a known "
    "misdetection).\n"
    "1. For every id in unscored_ids give a score from 0 to 1: how likely the goal is near that "
    "entity (1 for the goal itself, high for strongly related objects, such as a pillow when "
    "searching for a bed, low for unrelated ones).\n"
    "2. Choose the mode: \"find\" when a main entity (or a strongly related sub entity) is known, "
    "to go to it; else \"explore\".\n"
    f"3. Choose a direction to explore, one of {', '.join(DIRECTIONS)}, towards the most "
    "promising entities and unexplored space.\n"
    "Reply with one JSON object only: {\"scores\": {\"<id>\": <number>, ...}, \"mode\": "
    f"\"explore\" or \"find\", \"direction\": one of {json.dumps(list(DIRECTIONS))}, "
    "\"target\": the id of the main or sub entity to go to in find mode, else null}.")

JUDGE_PROMPT = (
    "You verify a robot's search for an object. Given the goal and views taken around the "
    "robot, say whether the goal is present in its immediate vicinity. Reply with one JSON object "
    "only: {\"confirmed\": true} or {\"confirmed\": false}.")


# seconds: the longest Retry-After a rate limit (HTTP 429) is waited for
MAX_RETRY_AFTER = 60.0
_JUDGE_SCHEMA = {"type": "object", "properties": {"confirmed": {"type": "boolean"}},
                 "required": ["confirmed"], "additionalProperties": False}
_JUDGE_TOKENS = 32


class ChatError(RuntimeError):
    """The chat backend failed and has no fallback to answer instead."""


class _Invalid(ValueError):
    """A reply that breaks the schema; ``kind``: what broke, the same for every reply that
    breaks it that way (``detail`` names the entity or value)."""

    def __init__(self, kind: str, detail: str = ""):
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind


class _RateLimited(OSError):
    """HTTP 429; ``wait``: the Retry-After seconds it gave, or None."""

    def __init__(self, wait: float | None):
        super().__init__("HTTP 429")
        self.wait = wait


def _number(value) -> bool:
    """A JSON number (not a boolean), finite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _retry_after(value: str | None) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or an HTTP date), or None."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        return max(0.0, email.utils.parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):
        return None


def _reason(err: Exception, timeout: float) -> tuple[str, str]:
    """A short, secret-free description of a failed attempt, and its kind (for counting)."""
    if isinstance(err, _Invalid):
        return f"invalid reply ({err})", f"invalid reply ({err.kind})"
    if isinstance(err, _RateLimited):
        return "HTTP 429", "HTTP 429"
    if isinstance(err, urllib.error.HTTPError):
        return (f"HTTP {err.code}",) * 2
    if isinstance(err, TimeoutError) or (isinstance(err, urllib.error.URLError)
                                         and isinstance(err.reason, TimeoutError)):
        return (f"timeout after {timeout:g} s",) * 2
    if isinstance(err, urllib.error.URLError):
        return (f"connection error ({type(err.reason).__name__})",) * 2
    return (f"connection error ({type(err).__name__})",) * 2


def _png_url(image: np.ndarray) -> str:
    """A data URL of the u8[h, w, 3] RGB ``image`` as PNG."""
    import cv2

    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buffer.tobytes()).decode("ascii")


# response formats, most constrained first: OpenAI's and vLLM's JSON Schema; llama-cpp-python's
# server's (json_object with the schema beside it); plain JSON mode
_FORMATS = ("json_schema", "json_object+schema", "json_object")


def latency_summary(seconds: Sequence[float]) -> dict | None:
    """``{"median", "p95", "max"}`` of request latencies in seconds; None for none."""
    latency = np.asarray(seconds, np.float64)
    if latency.size == 0:
        return None
    return {"median": float(np.median(latency)), "p95": float(np.percentile(latency, 95)),
            "max": float(latency.max())}


def _refuses_format(err: urllib.error.HTTPError) -> bool:
    """Whether an error status may be a refusal of the request's ``response_format``: 400 or 422,
    or a server error whose body names it (llama-cpp-python's server answers an unknown type
    with HTTP 500 and the validation error)."""
    if err.code in (400, 422):
        return True
    try:
        body = err.read()
    except (OSError, http.client.HTTPException):
        return False
    return err.code >= 500 and b"response_format" in body


def _response_format(fmt: str, schema: dict) -> dict:
    """The ``response_format`` of ``fmt`` (one of ``_FORMATS``) for a reply of ``schema``."""
    if fmt == "json_schema":
        return {"type": "json_schema", "json_schema": {"name": "reply", "strict": True,
                                                       "schema": schema}}
    if fmt == "json_object+schema":
        return {"type": "json_object", "schema": schema}
    return {"type": "json_object"}


def decision_schema(unscored: Sequence[str], targets: Sequence[str]) -> dict:
    """The JSON Schema of a stage reply: a score for each of ``unscored``, a mode, a direction,
    and a target among ``targets`` (the present main and sub entities) or null; with no target to
    go to, the mode can only be explore. (That find mode needs a target is what it cannot say:
    ``_parse_decision`` checks it.) A score is one of the tenths 0, 0.1, ..., 1: grammar-based
    servers (llama.cpp's) drop a number's ``minimum`` and ``maximum`` but keep an ``enum``; the
    parse takes any number in [0, 1]."""
    score = {"type": "number", "enum": [round(0.1 * k, 1) for k in range(11)]}
    target = ({"anyOf": [{"type": "string", "enum": list(targets)}, {"type": "null"}]}
              if targets else {"type": "null"})
    return {"type": "object", "properties": {
        "scores": {"type": "object", "properties": {i: score for i in unscored},
                   "required": list(unscored), "additionalProperties": False},
        "mode": {"type": "string", "enum": list(MODES) if targets else ["explore"]},
        "direction": {"type": "string", "enum": list(DIRECTIONS)},
        "target": target},
        "required": ["scores", "mode", "direction", "target"], "additionalProperties": False}


def reply_tokens(unscored: Sequence[str]) -> int:
    """``max_tokens`` that fits a stage reply scoring ``unscored``: 64 tokens for its keys,
    mode, direction and target, and 24 per score (an id like "node_12" and a number take about
    10; the rest is slack for whitespace)."""
    return 64 + 24 * len(unscored)


class _Stats:
    """What the client did, counted across threads (``ChatReasoner.stats``)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.requests = self.valid = self.cache_hits = self.fallbacks = 0
        self.failures: collections.Counter = collections.Counter()
        self.latency: list[float] = []

    def add(self, **counts) -> None:
        with self.lock:
            for name, n in counts.items():
                setattr(self, name, getattr(self, name) + n)

    def answered(self, seconds: float) -> None:
        with self.lock:
            self.requests += 1
            self.latency.append(seconds)

    def failed(self, kind: str) -> None:
        with self.lock:
            self.failures[kind] += 1


class ChatReasoner:
    """A chat-completions client as a ``Reasoner`` (see the module docstring).

    Args:
      base_url: the API root, e.g. "https://api.openai.com/v1" or "http://127.0.0.1:8080/v1".
      model: the model name sent in each request.
      api_key_env: the environment variable holding the API key.
      timeout: seconds per HTTP request.
      retries: attempts after a query's first failed one before the fallback answers (>= 0).
      backoff: the first retry's delay in seconds, doubled at each further one.
      cache_path: a JSONL cache file; None: in memory only.
      fallback: the prior that parses goals, judges without images and answers when the model
        fails; None: failures raise ``ChatError``.
      judge_with_images: verify by sending the judge scan to the model.
      max_tokens: the most tokens a stage reply may take; None: ``reply_tokens`` of its query.
      concurrency: requests of one ``decide`` call in flight together (>= 1).
      response_format: the first of ``_FORMATS`` to send: "json_schema" (the others where the
        server refuses it), "json_object+schema" or "json_object".
    """

    name = "chat"

    def __init__(self, base_url: str = "https://api.openai.com/v1", model: str = "gpt-4o-mini",
                 api_key_env: str = "OPENAI_API_KEY", timeout: float = 30.0, retries: int = 2,
                 backoff: float = 0.5, cache_path: str | Path | None = None,
                 fallback: PriorReasoner | None = None, judge_with_images: bool = False,
                 max_tokens: int | None = None, concurrency: int = 8,
                 response_format: str = "json_schema"):
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency}")
        if max_tokens is not None and max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1 or None, got {max_tokens}")
        if response_format not in _FORMATS:
            raise ValueError(f"response_format must be one of {', '.join(_FORMATS)}, got "
                             f"{response_format!r}")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key_env = api_key_env
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.backoff = float(backoff)
        self.cache_path = None if cache_path is None else Path(cache_path)
        self.fallback = fallback
        self.judge_with_images = bool(judge_with_images)
        self.max_tokens = max_tokens
        self.concurrency = int(concurrency)
        self.response_format = response_format
        self._format_note: str | None = None  # why the server got a later format instead
        self._lock = threading.Lock()  # the cache, its file and the response format
        self._stats = _Stats()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None  # started at need
        self._cache: dict[str, str] = {}
        if self.cache_path is not None and self.cache_path.exists():
            for line in self.cache_path.read_text().splitlines():
                try:
                    entry = json.loads(line)
                    self._cache[entry["key"]] = entry["content"]
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut short by an interrupted write
        backup = "none" if fallback is None else fallback.name
        judge = ("the model on the judge scan (PNG images)" if judge_with_images
                 else "none" if fallback is None else fallback.judge.description)
        self.description = (f"chat: {model} at {self.base_url} (OpenAI chat-completions "
                            f"protocol), fallback {backup}; judge: {judge}")

    def __repr__(self) -> str:
        return (f"ChatReasoner(base_url={self.base_url!r}, model={self.model!r}, "
                f"api_key_env={self.api_key_env!r}, cache_path={self.cache_path!r}, "
                f"fallback={self.fallback!r}, judge_with_images={self.judge_with_images}, "
                f"max_tokens={self.max_tokens}, concurrency={self.concurrency})")

    def _need_fallback(self, why: str) -> PriorReasoner:
        if self.fallback is None:
            raise ChatError(f"chat backend: {why}, and no fallback prior was given")
        return self.fallback

    def parse_goal(self, goal: str):
        """The fallback prior's goal parse (see the module docstring)."""
        return self._need_fallback("goal parsing uses the fallback prior").parse_goal(goal)

    def stats(self) -> dict:
        """What the client did so far: ``requests`` answered over HTTP (any status but a
        connection failure), ``valid_replies``, ``cache_hits``, ``fallbacks`` (queries the
        fallback answered), ``failures`` (failed attempts by reason), ``latency_s`` (median,
        95th percentile and maximum of the answered requests, None before any) and the
        ``response_format`` sent (with why, where the server refused ``json_schema``)."""
        st = self._stats
        with st.lock:
            return {
                "backend": self.name, "model": self.model, "requests": st.requests,
                "valid_replies": st.valid, "cache_hits": st.cache_hits,
                "fallbacks": st.fallbacks, "failures": dict(sorted(st.failures.items())),
                "latency_s": latency_summary(st.latency),
                "response_format": self.response_format, "response_format_note": self._format_note,
                "concurrency": self.concurrency}

    def latencies(self) -> list[float]:
        """The seconds of every answered request so far (to pool several clients' figures)."""
        with self._stats.lock:
            return list(self._stats.latency)

    # -- transport ---------------------------------------------------------------------------

    def _send(self, body: dict) -> dict:
        """POST ``body``; the parsed chat-completions response.

        Raises:
          _RateLimited: HTTP 429. urllib.error.HTTPError: any other error status. OSError,
          http.client.HTTPException: no answer. _Invalid: not a chat-completions response.
        """
        headers = {"Content-Type": "application/json"}
        if os.environ.get(self.api_key_env):
            headers["Authorization"] = "Bearer " + os.environ[self.api_key_env]
        request = urllib.request.Request(self.base_url + "/chat/completions", method="POST",
                                         data=json.dumps(body).encode(), headers=headers)
        start = time.perf_counter()
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                raw = response.read()
        except urllib.error.HTTPError as err:
            self._stats.answered(time.perf_counter() - start)
            if err.code == 429:
                raise _RateLimited(_retry_after(err.headers.get("Retry-After"))) from err
            raise
        self._stats.answered(time.perf_counter() - start)
        try:
            return json.loads(raw)
        except ValueError as err:
            raise _Invalid("not a chat-completions response") from err

    def _post(self, messages: list, schema: dict, max_tokens: int) -> str:
        """One request for a reply of JSON Schema ``schema``; the reply message's content.

        Raises:
          _Invalid: no message content, or a reply cut at ``max_tokens``; and ``_send``'s.
        """
        body = {"model": self.model, "messages": messages, "temperature": 0,
                "max_tokens": max_tokens}
        fmt = self.response_format
        try:
            response = self._send({**body, "response_format": _response_format(fmt, schema)})
        except urllib.error.HTTPError as err:
            if fmt not in _FORMATS[:-1] or not _refuses_format(err):
                raise
            # a server that does not take this format: try the next ones, and keep the first
            # that is accepted (a 400 may mean something else: then none is)
            for other in _FORMATS[_FORMATS.index(fmt) + 1:]:
                try:
                    response = self._send({**body, "response_format": _response_format(other,
                                                                                      schema)})
                except urllib.error.HTTPError as again:
                    if not _refuses_format(again):
                        raise
                    continue
                with self._lock:
                    if _FORMATS.index(other) > _FORMATS.index(self.response_format):
                        self.response_format = other
                        self._format_note = f"{fmt} refused (HTTP {err.code})"
                break
            else:
                raise err
        try:
            choice = response["choices"][0]
            content = choice["message"]["content"]
        except (KeyError, IndexError, TypeError) as err:
            raise _Invalid("not a chat-completions response") from err
        if choice.get("finish_reason") == "length":
            raise _Invalid("cut at max_tokens", str(max_tokens))
        if not isinstance(content, str):
            raise _Invalid("message content is not text")
        return content

    def _complete(self, messages: list, parse: Callable[[str], object], schema: dict,
                  max_tokens: int):
        """``parse(content)`` of a valid reply, from the cache or up to ``1 + retries``
        requests.

        Raises:
          ChatError: every attempt failed; the message is the last failure's reason.
        """
        key = hashlib.sha256(json.dumps([self.model, messages], sort_keys=True).encode()
                             ).hexdigest()
        with self._lock:
            cached = self._cache.get(key)
        if cached is not None:
            try:
                result = parse(cached)
                self._stats.add(cache_hits=1)
                return result
            except _Invalid:
                with self._lock:
                    self._cache.pop(key, None)  # cached under an older schema: ask again
        reason, wait = "", 0.0
        attempts = 1 + self.retries
        for attempt in range(attempts):
            if attempt:
                time.sleep(wait)
            try:
                content = self._post(messages, schema, max_tokens)
                result = parse(content)
            except (OSError, http.client.HTTPException, _Invalid) as err:
                reason, kind = _reason(err, self.timeout)
                self._stats.failed(kind)
                limited = getattr(err, "wait", None)
                wait = (min(limited, MAX_RETRY_AFTER) if limited is not None
                        else self.backoff * 2 ** attempt)
                continue
            self._stats.add(valid=1)
            with self._lock:
                self._cache[key] = content
                if self.cache_path is not None:
                    self.cache_path.parent.mkdir(parents=True, exist_ok=True)
                    with self.cache_path.open("a") as f:
                        f.write(json.dumps({"key": key, "content": content}) + "\n")
            return result
        raise ChatError(f"{reason} after {attempts} attempt{'s' if attempts > 1 else ''}")

    # -- stage decisions ---------------------------------------------------------------------

    def _messages(self, query: StageQuery, unscored: list[str]) -> list:
        """The system and user messages of ``query``."""
        user = {
            "goal": query.goal.goal,
            "main_target": [CATEGORIES[i] for i in query.goal.main],
            "sub_targets": [CATEGORIES[i] for i in query.goal.sub],
            "entities": query.gssl_json,
            "unscored_ids": unscored,
            "unexplored_frontier_m": {d: round(float(f), 1)
                                      for d, f in zip(DIRECTIONS, query.frontier)},
        }
        return [{"role": "system", "content": SYSTEM_PROMPT},
                {"role": "user", "content": json.dumps(user)}]

    def _parse_decision(self, content: str, query: StageQuery, ids: list[str],
                        unscored: list[str]) -> Decision:
        """The Decision of a reply ``content`` to ``query`` (``ids``: each row's record id).

        Raises:
          _Invalid: the reply breaks the schema.
        """
        try:
            reply = json.loads(content)
        except ValueError as err:
            raise _Invalid("not JSON") from err
        if not isinstance(reply, dict) or not isinstance(reply.get("scores"), dict):
            raise _Invalid("no scores object")
        for entity in unscored:
            value = reply["scores"].get(entity)
            if not (_number(value) and 0.0 <= value <= 1.0):
                raise _Invalid("score missing or outside [0, 1]", entity)
        if reply.get("mode") not in MODES:
            raise _Invalid("bad mode")
        if reply.get("direction") not in DIRECTIONS:
            raise _Invalid("bad direction")
        target = reply.get("target")
        kinds = {r["id"]: r["cls_type"] for r in query.gssl_json}
        if target is not None and (not isinstance(target, str) or target not in ids):
            raise _Invalid("target is not a present entity")
        view = query.entities
        if reply["mode"] == "find" and (kinds.get(target) not in ("main", "sub")
                                        or view.suppressed[ids.index(target)]):
            raise _Invalid("find mode needs a main or sub target")
        scores = np.array([reply["scores"][i] if i in unscored else 0.0 for i in ids], np.float32)
        scores = np.where(np.isnan(view.score), scores, view.score)
        scores = np.where(view.suppressed, 0.0, scores).astype(np.float32)
        return Decision(scores=scores, mode=reply["mode"], direction=reply["direction"],
                        target=ids.index(target) if reply["mode"] == "find" else -1,
                        backend=self.name)

    def _decide_one(self, query: StageQuery) -> Decision:
        """The model's Decision on ``query``.

        Raises:
          ValueError: an entity row whose slot has no record in the query's ``gssl_json``.
          ChatError: every attempt failed.
        """
        by_slot = {parse_id(r["id"]): r["id"] for r in query.gssl_json}
        missing = [int(s) for s in query.entities.slot if int(s) not in by_slot]
        if missing:
            raise ValueError(f"{query.episode_key}: entity slots {missing} have no GSSL record")
        ids = [by_slot[int(s)] for s in query.entities.slot]
        todo = np.isnan(query.entities.score) & ~query.entities.suppressed
        unscored = [i for i, t in zip(ids, todo) if t]
        kinds = {r["id"]: r["cls_type"] for r in query.gssl_json}
        targets = [i for i, gone in zip(ids, query.entities.suppressed)
                   if kinds[i] in ("main", "sub") and not gone]
        parse = functools.partial(self._parse_decision, query=query, ids=ids, unscored=unscored)
        tokens = reply_tokens(unscored) if self.max_tokens is None else self.max_tokens
        return self._complete(self._messages(query, unscored), parse,
                              decision_schema(unscored, targets), tokens)

    def submit(self, queries: Sequence[StageQuery]) -> list[concurrent.futures.Future]:
        """``decide`` without waiting: a future Decision per query, each answered by the model or,
        where it fails, by the fallback; ``concurrency`` requests in flight together across all
        calls, finishing in any order. A future raises ``_decide_one``'s errors (a ChatError
        only where there is no fallback)."""
        with self._lock:
            if self._pool is None:
                self._pool = concurrent.futures.ThreadPoolExecutor(
                    self.concurrency, thread_name_prefix="chat")
        return [self._pool.submit(self._answer, query) for query in queries]

    def _answer(self, query: StageQuery) -> Decision:
        try:
            return self._decide_one(query)
        except ChatError as err:
            backup = self._need_fallback(str(err))
            self._stats.add(fallbacks=1)
            return dataclasses.replace(backup.decide([query])[0], fallback=f"chat: {err}")

    def decide(self, queries: Sequence[StageQuery]) -> list[Decision]:
        """One request per query (or its cache hit), ``concurrency`` in flight together; failed
        ones answered by the fallback. The answers are in the order of ``queries``.

        Raises:
          ValueError: an entity row whose slot has no record in the query's ``gssl_json``.
          ChatError: a query failed and there is no fallback.
        """
        return [future.result() for future in self.submit(queries)]

    # -- judge -------------------------------------------------------------------------------

    @staticmethod
    def _parse_verdict(content: str) -> bool:
        """The ``confirmed`` flag of a judge reply.

        Raises:
          _Invalid: not ``{"confirmed": bool}``.
        """
        try:
            reply = json.loads(content)
        except ValueError as err:
            raise _Invalid("not JSON") from err
        if not isinstance(reply, dict) or not isinstance(reply.get("confirmed"), bool):
            raise _Invalid("no boolean confirmed")
        return reply["confirmed"]

    def verify(self, request: JudgeRequest) -> Verdict:
        """The model's verdict on the judge scan, or the fallback's judge (see the module
        docstring); a failed or image-less model judgement falls back, flagged."""
        if not self.judge_with_images:
            return self._need_fallback("judging without images uses the fallback's judge"
                                       ).verify(request)
        if request.images is None or len(request.images) == 0:
            why = "no judge images"
        else:
            content = [{"type": "text", "text": f"Goal: {request.goal.goal}. Is it present in "
                                                f"the immediate vicinity in these views?"}]
            content += [{"type": "image_url", "image_url": {"url": _png_url(image)}}
                        for image in request.images]
            messages = [{"role": "system", "content": JUDGE_PROMPT},
                        {"role": "user", "content": content}]
            try:
                return Verdict(confirmed=self._complete(messages, self._parse_verdict,
                                                        _JUDGE_SCHEMA, _JUDGE_TOKENS),
                               backend=self.name)
            except ChatError as err:
                why = str(err)
        verdict = self._need_fallback(why).verify(request)
        self._stats.add(fallbacks=1)
        return dataclasses.replace(verdict, fallback=f"chat: {why}")
