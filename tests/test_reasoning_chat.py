"""The chat backend against a local server speaking the OpenAI chat-completions protocol:
requests, strict validation, retries on errors and timeouts, fallback, cache, API key, judge."""
import base64
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np
import pytest

from eval.world.scenes.vocabulary import category_id
from perception.gssl import MAIN, NODE, SUB
from perception.reasoning import (DIRECTIONS, ChatError, ChatReasoner, EntityView, GoalSpec,
                                  JudgeRequest, SimulatedJudge, StageQuery, make_reasoner)
from perception.reasoning.chat import decision_schema, reply_tokens

BED, PILLOW, TABLE = (category_id(n) for n in ("bed", "pillow", "table"))
KEY_ENV, SECRET = "MVPNAV_TEST_CHAT_KEY", "sk-test-9f8e7d6c5b4a"


class Server:
    """A chat-completions server on 127.0.0.1 answering from a script of replies.

    Each reply is ``(status, content, delay, extra)``: an HTTP status, the assistant message's
    content (a str; a dict is JSON-encoded), seconds to sleep first, and ``extra`` with
    ``finish_reason`` (default "stop") and response ``headers``. The last reply repeats. A
    ``respond(body)`` function, when set, gives each request's reply instead.
    """

    def __init__(self):
        self.script, self.requests, self.respond = [], [], None
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.requests.append({"path": self.path, "body": body,
                                            "auth": self.headers.get("Authorization")})
                    n = len(server.requests)
                status, content, delay, extra = (
                    server.respond(body) if server.respond is not None
                    else server.script[min(n, len(server.script)) - 1])
                time.sleep(delay)
                if not isinstance(content, str):
                    content = json.dumps(content)
                payload = json.dumps({"id": "x", "object": "chat.completion", "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": content},
                     "finish_reason": extra.get("finish_reason", "stop")}]}).encode()
                try:
                    self.send_response(status)
                    for name, value in extra.get("headers", {}).items():
                        self.send_header(name, value)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except OSError:
                    pass  # the client gave up (timeout)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, args=(0.01,), daemon=True).start()

    def reply(self, *contents, status=200, delay=0.0, **extra):
        self.script += [(status, c, delay, extra) for c in contents]
        return self


@pytest.fixture
def server():
    s = Server()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


def fallback():
    return make_reasoner("cooccurrence", judge=SimulatedJudge(accuracy=1.0))


def chat(server, **kw):
    kw = {"base_url": server.url, "model": "test-model", "api_key_env": KEY_ENV, "timeout": 2.0,
          "retries": 2, "backoff": 0.001, "fallback": fallback(), **kw}
    return ChatReasoner(**kw)


def stage_query(key="scene/ep0"):
    """Four entities: a bed (main, unscored), a pillow (sub, unscored), a table scored 0.4 and a
    rejected bed (suppressed)."""
    entities = EntityView(
        slot=np.array([3, 5, 8, 9]), label=np.array([BED, PILLOW, TABLE, BED]),
        center=np.array([[2, 1, .5], [2, 1.5, .6], [-1, 0, .4], [0, 3, .5]], np.float32),
        size=np.ones((4, 3), np.float32), kind=np.array([MAIN, SUB, NODE, MAIN]),
        explored=np.array([False, False, True, False]),
        suppressed=np.array([False, False, False, True]),
        score=np.array([np.nan, np.nan, 0.4, np.nan], np.float32))
    records = [
        {"id": "main_3", "caption": "bed", "position": "to the front-left, 2.24m away",
         "explore": False, "exploration_score": None, "cls_type": "main"},
        {"id": "sub_5", "caption": "pillow", "position": "to the front-left, 2.50m away",
         "explore": False, "exploration_score": None, "cls_type": "sub"},
        {"id": "node_8", "caption": "table", "position": "directly behind, 1.00m away",
         "explore": True, "exploration_score": 0.4, "cls_type": "node"},
        {"id": "main_9", "caption": "bed", "position": "to the left, 3.00m away",
         "explore": False, "exploration_score": 0.0, "cls_type": "rejected"},
    ]
    return StageQuery(episode_key=key, stage=2, goal=GoalSpec("bed", (BED,), (PILLOW,)),
                      pose=np.zeros(3, np.float32), entities=entities,
                      frontier=np.array([1.0, 2.0, 0.5], np.float32), gssl_json=records)


GOOD = {"scores": {"main_3": 0.95, "sub_5": 0.6}, "mode": "find", "direction": "left-front",
        "target": "main_3"}


def test_valid_reply_becomes_the_decision(server):
    server.reply(GOOD)
    d = chat(server).decide([stage_query()])[0]
    np.testing.assert_allclose(d.scores, [0.95, 0.6, 0.4, 0.0])
    assert (d.mode, d.direction, d.target, d.backend, d.fallback) == (
        "find", "left-front", 0, "chat", None)
    (request,) = server.requests
    body = request["body"]
    assert request["path"] == "/v1/chat/completions"
    assert body["model"] == "test-model" and body["temperature"] == 0
    assert body["max_tokens"] == reply_tokens(["main_3", "sub_5"])
    schema = body["response_format"]["json_schema"]["schema"]
    assert body["response_format"]["type"] == "json_schema"
    assert schema == decision_schema(["main_3", "sub_5"], ["main_3", "sub_5"])  # main_9: rejected
    assert schema["properties"]["target"]["anyOf"][0]["enum"] == ["main_3", "sub_5"]
    assert schema["properties"]["scores"]["required"] == ["main_3", "sub_5"]
    assert [m["role"] for m in body["messages"]] == ["system", "user"]
    user = json.loads(body["messages"][1]["content"])
    assert user["goal"] == "bed" and user["sub_targets"] == ["pillow"]
    assert user["entities"] == stage_query().gssl_json
    assert user["unscored_ids"] == ["main_3", "sub_5"]


def test_explore_reply_has_no_target(server):
    server.reply({"scores": {"main_3": 0.2, "sub_5": 0.1}, "mode": "explore", "direction": "front",
                  "target": None})
    d = chat(server).decide([stage_query()])[0]
    assert (d.mode, d.direction, d.target, d.fallback) == ("explore", "front", -1, None)


def test_malformed_json_is_retried(server):
    server.reply("{not json", GOOD)
    d = chat(server).decide([stage_query()])[0]
    assert d.backend == "chat" and d.fallback is None and len(server.requests) == 2


@pytest.mark.parametrize("bad", [
    {"scores": {"main_3": 0.9}, "mode": "find", "direction": "front", "target": "main_3"},
    {**GOOD, "scores": {"main_3": 1.3, "sub_5": 0.2}},
    {**GOOD, "scores": {"main_3": True, "sub_5": 0.2}},
    {**GOOD, "mode": "judge"},
    {**GOOD, "direction": "back"},
    {**GOOD, "target": None},
    {**GOOD, "target": "main_9"},  # rejected
    {**GOOD, "target": "node_8"},  # not a main or sub entity
    {**GOOD, "target": "main_77"},  # not present
    [GOOD],
], ids=["missing-score", "out-of-range", "bool-score", "bad-mode", "bad-direction",
        "find-without-target", "rejected-target", "node-target", "absent-target", "not-object"])
def test_invalid_replies_fall_back(server, bad):
    server.reply(bad)
    q = stage_query()
    d = chat(server).decide([q])[0]
    assert len(server.requests) == 3
    assert d.fallback.startswith("chat: invalid reply") and "after 3 attempts" in d.fallback
    expected = fallback().decide([q])[0]
    assert d.backend == "cooccurrence" and (d.mode, d.direction, d.target) == (
        expected.mode, expected.direction, expected.target)
    np.testing.assert_array_equal(d.scores, expected.scores)


def test_http_errors_are_retried(server):
    server.reply("oops", status=500).reply("slow down", status=429).reply(GOOD)
    d = chat(server).decide([stage_query()])[0]
    assert d.backend == "chat" and len(server.requests) == 3


def test_timeout_is_retried(server):
    server.reply(GOOD, delay=0.6).reply(GOOD)
    start = time.perf_counter()
    d = chat(server, timeout=0.2).decide([stage_query()])[0]
    assert d.backend == "chat" and len(server.requests) == 2
    assert time.perf_counter() - start < 0.6


def test_repeated_timeouts_fall_back_with_the_reason(server):
    server.reply(GOOD, delay=0.5)
    d = chat(server, timeout=0.2, retries=1).decide([stage_query()])[0]
    assert d.fallback == "chat: timeout after 0.2 s after 2 attempts"


def test_repeated_failure_falls_back_or_raises(server):
    server.reply("down", status=503)
    d = chat(server).decide([stage_query(), stage_query("scene/ep1")])
    assert [x.fallback for x in d] == ["chat: HTTP 503 after 3 attempts"] * 2
    assert len(server.requests) == 6
    with pytest.raises(ChatError, match="HTTP 503.*no fallback"):
        chat(server, fallback=None).decide([stage_query()])


def test_connection_refused_falls_back(server):
    url = server.url
    server.httpd.shutdown()
    server.httpd.server_close()
    d = ChatReasoner(base_url=url, retries=1, backoff=0.001, fallback=fallback()).decide(
        [stage_query()])[0]
    assert d.fallback.startswith("chat: connection error")


def test_backoff_grows_exponentially(server):
    server.reply("down", status=500)
    start = time.perf_counter()
    chat(server, backoff=0.1, retries=2).decide([stage_query()])
    assert time.perf_counter() - start >= 0.1 + 0.2


def test_cache_in_memory_and_on_disk(server, tmp_path):
    server.reply(GOOD)
    path = tmp_path / "cache.jsonl"
    r = chat(server, cache_path=path)
    first = r.decide([stage_query()])[0]
    second = r.decide([stage_query()])[0]
    assert len(server.requests) == 1
    np.testing.assert_array_equal(first.scores, second.scores)
    assert len(path.read_text().splitlines()) == 1
    path.write_text(path.read_text() + '{"key": "trunc')  # an interrupted write is skipped
    third = chat(server, cache_path=path).decide([stage_query()])[0]
    assert len(server.requests) == 1 and third.target == first.target
    other = chat(server, cache_path=path, model="other-model").decide([stage_query()])[0]
    assert len(server.requests) == 2 and other.backend == "chat"


def test_a_cached_reply_that_no_longer_validates_is_asked_again(server, tmp_path):
    server.reply(GOOD)
    path = tmp_path / "cache.jsonl"
    chat(server, cache_path=path).decide([stage_query()])
    entry = json.loads(path.read_text())
    path.write_text(json.dumps({**entry, "content": "{}"}) + "\n")
    d = chat(server, cache_path=path).decide([stage_query()])[0]
    assert d.fallback is None and len(server.requests) == 2


def test_invalid_replies_are_not_cached(server):
    server.reply("{}", GOOD)
    r = chat(server, retries=0)
    assert r.decide([stage_query()])[0].fallback is not None
    assert r.decide([stage_query()])[0].fallback is None
    assert len(server.requests) == 2


def test_api_key_is_sent_and_never_kept(server, tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_ENV, SECRET)
    server.reply(GOOD)
    path = tmp_path / "cache.jsonl"
    r = chat(server, cache_path=path)
    d = r.decide([stage_query()])[0]
    assert server.requests[0]["auth"] == f"Bearer {SECRET}"
    for text in (repr(r), r.description, path.read_text(), repr(d), repr(vars(r))):
        assert SECRET not in text
    monkeypatch.delenv(KEY_ENV)
    chat(server).decide([stage_query("scene/ep1")])
    assert server.requests[1]["auth"] is None


def test_slot_without_a_record_is_an_error(server):
    q = stage_query()
    q = StageQuery(**{**vars(q), "gssl_json": q.gssl_json[1:]})
    with pytest.raises(ValueError, match=r"\[3\]"):
        chat(server).decide([q])
    assert server.requests == []


def test_parse_goal_uses_the_fallback(server):
    assert chat(server).parse_goal("bed") == fallback().parse_goal("bed")
    with pytest.raises(ChatError, match="fallback"):
        chat(server, fallback=None).parse_goal("bed")


def judge_request(images):
    return JudgeRequest(episode_key="scene/ep0", attempt=1, goal=GoalSpec("bed", (BED,), ()),
                        label=BED, evidence=0.5, images=images)


def test_judge_sends_png_images(server):
    server.reply({"confirmed": False})
    images = np.random.default_rng(0).integers(0, 256, (2, 12, 16, 3), dtype=np.uint8)
    v = chat(server, judge_with_images=True).verify(judge_request(images))
    assert (v.confirmed, v.backend, v.fallback) == (False, "chat", None)
    parts = server.requests[0]["body"]["messages"][1]["content"]
    urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    assert len(urls) == 2 and all(u.startswith("data:image/png;base64,") for u in urls)
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(urls[1].split(",", 1)[1]), np.uint8),
                           cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(decoded, images[1])


def test_judge_falls_back_on_bad_replies_and_without_images(server):
    server.reply({"confirmed": "yes"})
    v = chat(server, judge_with_images=True).verify(
        judge_request(np.zeros((1, 4, 4, 3), np.uint8)))
    assert (v.confirmed, v.backend) == (True, "simulated-judge")  # the oracle fallback judge
    assert v.fallback.startswith("chat: invalid reply")
    assert chat(server, judge_with_images=True).verify(judge_request(None)).fallback == (
        "chat: no judge images")
    plain = chat(server).verify(judge_request(None))
    assert (plain.confirmed, plain.backend, plain.fallback) == (True, "simulated-judge", None)
    assert len(server.requests) == 3


def test_make_reasoner_chat_defaults_to_the_cooccurrence_fallback():
    r = make_reasoner("chat", base_url="http://127.0.0.1:9/v1")
    assert r.name == "chat" and r.fallback.name == "cooccurrence" and "gpt-4o-mini" in r.description


def test_a_server_that_refuses_json_schema_gets_json_object_from_then_on(server):
    def respond(body):
        if body["response_format"]["type"] == "json_schema":
            return 400, "response_format json_schema is not supported", 0.0, {}
        return 200, GOOD, 0.0, {}

    server.respond = respond
    r = chat(server)
    assert r.decide([stage_query()])[0].fallback is None
    assert r.decide([stage_query("scene/ep1")])[0].fallback is None  # the cache: same messages
    r.decide([StageQuery(**{**vars(stage_query()), "frontier": np.ones(3, np.float32)})])
    formats = [q["body"]["response_format"]["type"] for q in server.requests]
    assert formats == ["json_schema", "json_object", "json_object"]
    assert "schema" in server.requests[-1]["body"]["response_format"]
    stats = r.stats()
    assert stats["response_format"] == "json_object+schema"
    assert stats["response_format_note"] == "json_schema refused (HTTP 400)"
    assert (stats["requests"], stats["valid_replies"], stats["cache_hits"]) == (3, 2, 1)


def test_a_server_that_refuses_any_schema_gets_plain_json_object(server):
    def respond(body):
        if body["response_format"] != {"type": "json_object"}:
            return 422, "unknown field", 0.0, {}
        return 200, GOOD, 0.0, {}

    server.respond = respond
    r = chat(server)
    assert r.decide([stage_query()])[0].fallback is None
    assert len(server.requests) == 3 and r.stats()["response_format"] == "json_object"


def test_a_400_that_json_object_does_not_mend_keeps_json_schema(server):
    server.reply("bad request", status=400)
    r = chat(server, retries=0)
    assert r.decide([stage_query()])[0].fallback == "chat: HTTP 400 after 1 attempt"
    assert r.stats()["response_format"] == "json_schema"


def test_a_reply_cut_at_max_tokens_is_invalid(server):
    server.reply(GOOD, finish_reason="length")
    r = chat(server, max_tokens=40)
    d = r.decide([stage_query()])[0]
    assert d.fallback == "chat: invalid reply (cut at max_tokens: 40) after 3 attempts"
    assert {q["body"]["max_tokens"] for q in server.requests} == {40}
    assert r.stats()["failures"] == {"invalid reply (cut at max_tokens)": 3}


def test_rate_limits_wait_for_retry_after(server):
    server.reply("slow down", status=429, headers={"Retry-After": "0.4"}).reply(GOOD)
    start = time.perf_counter()
    r = chat(server, backoff=0.001)
    assert r.decide([stage_query()])[0].fallback is None
    assert time.perf_counter() - start >= 0.4
    assert r.stats()["failures"] == {"HTTP 429": 1}


def frontier_query(k: int) -> StageQuery:
    """Query ``k``: its frontier is largest, 3 + k metres, in direction ``k % 3``."""
    frontier = np.full(3, 0.5, np.float32)
    frontier[k % 3] = 3.0 + k
    return StageQuery(**{**vars(stage_query(f"scene/ep{k}")), "frontier": frontier})


def test_requests_are_in_flight_together_and_answers_keep_their_order(server):
    delays = [0.45, 0.05, 0.3, 0.15, 0.4, 0.1]  # finish out of order

    def respond(body):
        frontier = json.loads(body["messages"][1]["content"])["unexplored_frontier_m"]
        best = max(frontier, key=frontier.get)
        k = round(frontier[best] - 3.0)
        return 200, {**GOOD, "mode": "explore", "target": None, "direction": best}, delays[k], {}

    server.respond = respond
    queries = [frontier_query(k) for k in range(6)]
    start = time.perf_counter()
    together = chat(server, concurrency=6).decide(queries)
    parallel = time.perf_counter() - start
    assert [d.direction for d in together] == [DIRECTIONS[k % 3] for k in range(6)]
    assert all(d.fallback is None for d in together)
    assert parallel < 0.9 * sum(delays) / 2
    start = time.perf_counter()
    one_by_one = chat(server, concurrency=1).decide(queries)
    assert time.perf_counter() - start >= sum(delays)
    assert [d.direction for d in one_by_one] == [d.direction for d in together]
    stats = chat(server).stats()
    assert stats["requests"] == 0 and stats["latency_s"] is None


def test_stats_count_requests_failures_and_latency(server):
    server.reply("oops", status=500).reply(GOOD, delay=0.2)
    r = chat(server)
    r.decide([stage_query()])
    r.decide([stage_query()])  # a cache hit
    stats = r.stats()
    assert (stats["requests"], stats["valid_replies"], stats["cache_hits"],
            stats["fallbacks"]) == (2, 1, 1, 0)
    assert stats["failures"] == {"HTTP 500": 1}
    assert 0.2 <= stats["latency_s"]["max"] < 2.0
    assert stats["latency_s"]["median"] <= stats["latency_s"]["p95"] <= stats["latency_s"]["max"]


def test_the_config_knows_every_response_format():
    from eval.run.config import CHAT_FORMATS
    from perception.reasoning.chat import _FORMATS
    assert CHAT_FORMATS == _FORMATS
