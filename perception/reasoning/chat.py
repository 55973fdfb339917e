"""A language-model backend over the OpenAI chat-completions protocol (stdlib HTTP only).

Works with any server that speaks ``POST {base_url}/chat/completions``: OpenAI (GPT-4o-mini), a
local Ollama, vLLM or llama.cpp server. Each stage query becomes one request: a system message
describing the task and the reply's schema, and a user message with the goal, its main and sub
categories, the GSSL JSON (``perception.gssl_json``), the ids to score and the frontier per
direction; ``temperature`` 0 and ``response_format`` json_object.

The reply is validated strictly: a JSON object whose ``scores`` maps every unscored entity id to a
number in [0, 1], ``mode`` in MODES, ``direction`` in DIRECTIONS and ``target`` an entity id or
null; in find mode ``target`` must name a main or sub entity that is present (not rejected). In
the Decision, suppressed rows get 0 and already-scored rows keep their score, as in ``prior``.

HTTP errors (429 and 5xx included), timeouts, connection errors and invalid replies are retried
with exponential backoff (``backoff * 2**k`` seconds); after ``retries`` failed attempts the
``fallback`` prior answers, its Decision flagged ``fallback="chat: <reason>"``. Goal parsing is
the fallback prior's (a goal's categories must be the vocabulary's, and the GSSL's MAIN and SUB
kinds come from them before any entity exists). Judge mode: with ``judge_with_images`` the scan
frames go to the model as PNG data URLs (the vision message format) and it answers
``{"confirmed": bool}``; otherwise the fallback's judge answers.

Valid replies are cached by the sha256 of the model and the messages: in memory, and appended to
the JSONL file ``cache_path`` (read back on start) when given. The API key is read from the
environment variable ``api_key_env`` at each request and sent as ``Authorization: Bearer``; it is
never stored on the object, logged, cached or put into a Decision. No key set: no header (local
servers).
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import hashlib
import http.client
import json
import math
import os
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

__all__ = ["SYSTEM_PROMPT", "JUDGE_PROMPT", "ChatError", "ChatReasoner"]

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


class ChatError(RuntimeError):
    """The chat backend failed and has no fallback to answer instead."""


class _Invalid(ValueError):
    """A reply that breaks the schema."""


def _number(value) -> bool:
    """A JSON number (not a boolean), finite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _reason(err: Exception, timeout: float) -> str:
    """A short, secret-free description of a failed attempt."""
    if isinstance(err, _Invalid):
        return f"invalid reply ({err})"
    if isinstance(err, urllib.error.HTTPError):
        return f"HTTP {err.code}"
    if isinstance(err, TimeoutError) or (isinstance(err, urllib.error.URLError)
                                         and isinstance(err.reason, TimeoutError)):
        return f"timeout after {timeout:g} s"
    if isinstance(err, urllib.error.URLError):
        return f"connection error ({type(err.reason).__name__})"
    return f"connection error ({type(err).__name__})"


def _png_url(image: np.ndarray) -> str:
    """A data URL of the u8[h, w, 3] RGB ``image`` as PNG."""
    import cv2

    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buffer.tobytes()).decode("ascii")


class ChatReasoner:
    """A chat-completions client as a ``Reasoner`` (see the module docstring).

    Args:
      base_url: the API root, e.g. "https://api.openai.com/v1" or "http://127.0.0.1:8080/v1".
      model: the model name sent in each request.
      api_key_env: the environment variable holding the API key.
      timeout: seconds per HTTP request.
      retries: attempts per query before the fallback answers (>= 1).
      backoff: the first retry's delay in seconds, doubled at each further one.
      cache_path: a JSONL cache file; None: in memory only.
      fallback: the prior that parses goals, judges without images and answers when the model
        fails; None: failures raise ``ChatError``.
      judge_with_images: verify by sending the judge scan to the model.
    """

    name = "chat"

    def __init__(self, base_url: str = "https://api.openai.com/v1", model: str = "gpt-4o-mini",
                 api_key_env: str = "OPENAI_API_KEY", timeout: float = 30.0, retries: int = 3,
                 backoff: float = 0.5, cache_path: str | Path | None = None,
                 fallback: PriorReasoner | None = None, judge_with_images: bool = False):
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries}")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key_env = api_key_env
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.backoff = float(backoff)
        self.cache_path = None if cache_path is None else Path(cache_path)
        self.fallback = fallback
        self.judge_with_images = bool(judge_with_images)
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
                f"fallback={self.fallback!r}, judge_with_images={self.judge_with_images})")

    def _need_fallback(self, why: str) -> PriorReasoner:
        if self.fallback is None:
            raise ChatError(f"chat backend: {why}, and no fallback prior was given")
        return self.fallback

    def parse_goal(self, goal: str):
        """The fallback prior's goal parse (see the module docstring)."""
        return self._need_fallback("goal parsing uses the fallback prior").parse_goal(goal)

    # -- transport ---------------------------------------------------------------------------

    def _post(self, messages: list) -> str:
        """One request; the reply message's content."""
        body = {"model": self.model, "messages": messages, "temperature": 0,
                "response_format": {"type": "json_object"}}
        headers = {"Content-Type": "application/json"}
        if os.environ.get(self.api_key_env):
            headers["Authorization"] = "Bearer " + os.environ[self.api_key_env]
        request = urllib.request.Request(self.base_url + "/chat/completions", method="POST",
                                         data=json.dumps(body).encode(), headers=headers)
        with urllib.request.urlopen(request, timeout=self.timeout) as response:
            raw = response.read()
        try:
            content = json.loads(raw)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError) as err:
            raise _Invalid("not a chat-completions response") from err
        if not isinstance(content, str):
            raise _Invalid("message content is not text")
        return content

    def _complete(self, messages: list, parse: Callable[[str], object]):
        """``parse(content)`` of a valid reply, from the cache or up to ``retries`` requests.

        Raises:
          ChatError: every attempt failed; the message is the last failure's reason.
        """
        key = hashlib.sha256(json.dumps([self.model, messages], sort_keys=True).encode()
                             ).hexdigest()
        if key in self._cache:
            try:
                return parse(self._cache[key])
            except _Invalid:
                del self._cache[key]  # cached under an older schema: ask again
        reason = ""
        for attempt in range(self.retries):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                content = self._post(messages)
                result = parse(content)
            except (OSError, http.client.HTTPException, _Invalid) as err:
                reason = _reason(err, self.timeout)
                continue
            self._cache[key] = content
            if self.cache_path is not None:
                self.cache_path.parent.mkdir(parents=True, exist_ok=True)
                with self.cache_path.open("a") as f:
                    f.write(json.dumps({"key": key, "content": content}) + "\n")
            return result
        raise ChatError(f"{reason} after {self.retries} attempts")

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
                raise _Invalid(f"score of {entity} missing or outside [0, 1]")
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

    def decide(self, queries: Sequence[StageQuery]) -> list[Decision]:
        """One request per query (or its cache hit); failed ones answered by the fallback.

        Raises:
          ValueError: an entity row whose slot has no record in the query's ``gssl_json``.
          ChatError: a query failed and there is no fallback.
        """
        decisions: list[Decision | None] = []
        failed: dict[int, str] = {}
        for q, query in enumerate(queries):
            by_slot = {parse_id(r["id"]): r["id"] for r in query.gssl_json}
            missing = [int(s) for s in query.entities.slot if int(s) not in by_slot]
            if missing:
                raise ValueError(f"{query.episode_key}: entity slots {missing} have no GSSL record")
            ids = [by_slot[int(s)] for s in query.entities.slot]
            todo = np.isnan(query.entities.score) & ~query.entities.suppressed
            unscored = [i for i, t in zip(ids, todo) if t]
            parse = functools.partial(self._parse_decision, query=query, ids=ids,
                                      unscored=unscored)
            try:
                decisions.append(self._complete(self._messages(query, unscored), parse))
            except ChatError as err:
                failed[q] = str(err)
                decisions.append(None)
        if failed:
            backup = self._need_fallback(next(iter(failed.values())))
            answers = backup.decide([queries[q] for q in failed])
            for (q, why), answer in zip(failed.items(), answers):
                decisions[q] = dataclasses.replace(answer, fallback=f"chat: {why}")
        return decisions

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
                return Verdict(confirmed=self._complete(messages, self._parse_verdict),
                               backend=self.name)
            except ChatError as err:
                why = str(err)
        verdict = self._need_fallback(why).verify(request)
        return dataclasses.replace(verdict, fallback=f"chat: {why}")
