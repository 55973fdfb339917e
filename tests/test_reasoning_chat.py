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
from perception.reasoning import (ChatError, ChatReasoner, EntityView, GoalSpec, JudgeRequest,
                                  SimulatedJudge, StageQuery, make_reasoner)

BED, PILLOW, TABLE = (category_id(n) for n in ("bed", "pillow", "table"))
KEY_ENV, SECRET = "MVPNAV_TEST_CHAT_KEY", "sk-test-9f8e7d6c5b4a"


class Server:
    """A chat-completions server on 127.0.0.1 answering from a script of replies.

    Each reply is ``(status, content, delay)``: an HTTP status, the assistant message's content
    (a str; a dict is JSON-encoded) and seconds to sleep first. The last reply repeats.
    """

    def __init__(self):
        self.script, self.requests = [], []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "body": body,
                                        "auth": self.headers.get("Authorization")})
                status, content, delay = server.script[min(len(server.requests),
                                                           len(server.script)) - 1]
                time.sleep(delay)
                if not isinstance(content, str):
                    content = json.dumps(content)
                payload = json.dumps({"id": "x", "object": "chat.completion", "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": content},
                     "finish_reason": "stop"}]}).encode()
                try:
                    self.send_response(status)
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

    def reply(self, *contents, status=200, delay=0.0):
        self.script += [(status, c, delay) for c in contents]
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
          "retries": 3, "backoff": 0.001, "fallback": fallback(), **kw}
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
    assert body["response_format"] == {"type": "json_object"}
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
    d = chat(server, timeout=0.2, retries=2).decide([stage_query()])[0]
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
    d = ChatReasoner(base_url=url, retries=2, backoff=0.001, fallback=fallback()).decide(
        [stage_query()])[0]
    assert d.fallback.startswith("chat: connection error")


def test_backoff_grows_exponentially(server):
    server.reply("down", status=500)
    start = time.perf_counter()
    chat(server, backoff=0.1, retries=3).decide([stage_query()])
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
    r = chat(server, retries=1)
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
