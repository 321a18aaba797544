"""The OpenAI-compatible backend against a loopback server that stands in for vLLM / SGLang / Ollama.

The server (`fake_server.FakeChatServer`) speaks the chat-completions format and can answer slowly, with errors,
with Retry-After, or with malformed JSON; it records every request and the peak number in flight.
"""

from __future__ import annotations

import base64
import io
import json
import socket
import threading
import time

import pytest
from PIL import Image

from mpi_data.autolabel import AutolabelConfig, Failure, autolabel
from mpi_data.autolabel.backend import CaptionRequest
from mpi_data.autolabel.server import ChatClient, OpenAICaptioner, chat_endpoint, retry_after_s
from mpi_data.records import TripletRecord
from mpi_data.shards.read import read_parquet_shard
from mpi_data.shards.tables import read_records
from mpi_data.shards.validate import validate
from tests.autolabel.dataset import make_sample
from tests.autolabel.fake_server import FakeChatServer, Reply, completion, say

CONTENT = [{"type": "text", "text": "describe"}]


class Sleeps(list):
    """Records the delays a client asks for instead of sleeping."""

    def __call__(self, s: float) -> None:
        self.append(s)


def client(url, **kw) -> ChatClient:
    kw.setdefault("sleep", Sleeps())
    kw.setdefault("seed", 0)
    return ChatClient(url, "served-model", **kw)


def test_success_sends_the_chat_completions_format(monkeypatch):
    s = make_sample(0, "train")
    with FakeChatServer(say("picks up the cup")) as srv:
        cap = OpenAICaptioner(client(srv.url, api_key="sk-test"), image_mode="pair", max_tokens=20)
        [(req, ans)] = list(cap.stream([CaptionRequest("a", "What happens?", s.images["init"], s.images["final"])]))
    assert ans.text == "picks up the cup" and ans.error is None and ans.attempts == 1
    seen = srv.requests[0]
    assert seen.headers["Authorization"] == "Bearer sk-test"
    body = seen.body
    assert body["model"] == "served-model" and body["max_tokens"] == 20 and body["temperature"] == 0.0
    [msg] = body["messages"]
    assert msg["role"] == "user"
    urls = [p["image_url"]["url"] for p in msg["content"] if p["type"] == "image_url"]
    assert [p["text"] for p in msg["content"] if p["type"] == "text"] == ["What happens?"]
    assert all(u.startswith("data:image/jpeg;base64,") for u in urls)
    assert [base64.b64decode(u.split(",", 1)[1]) for u in urls] == [s.images["init"], s.images["final"]]


def test_side_by_side_sends_one_wide_image():
    s = make_sample(1, "train")
    with FakeChatServer(say("ok")) as srv:
        cap = OpenAICaptioner(client(srv.url), image_mode="side-by-side")
        list(cap.stream([CaptionRequest("a", "p", s.images["init"], s.images["final"])]))
    [url] = [p["image_url"]["url"] for p in srv.requests[0].body["messages"][0]["content"] if p["type"] == "image_url"]
    img = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    assert img.height == 64 and img.width > 128


def test_server_errors_are_retried_with_growing_backoff():
    def behave(n, body):
        return Reply(500, {"error": "overloaded"}) if n < 3 else Reply(200, completion("done"))

    with FakeChatServer(behave) as srv:
        c = client(srv.url, max_retries=4, backoff_s=0.5)
        ans = c.complete(CONTENT)
    assert (ans.text, ans.attempts, len(srv.requests)) == ("done", 4, 4)
    d = c.sleep
    assert len(d) == 3 and 0.25 <= d[0] <= 0.5 and 0.5 <= d[1] <= 1.0 and 1.0 <= d[2] <= 2.0  # exponential + jitter


def test_server_errors_give_up_after_max_retries():
    with FakeChatServer(lambda n, body: Reply(503, b"busy")) as srv:
        ans = client(srv.url, max_retries=2, backoff_s=0.01).complete(CONTENT)
    assert ans.error == Failure.server_error and ans.transient and ans.attempts == 3 and len(srv.requests) == 3
    assert "503" in ans.detail


def test_client_errors_are_not_retried():
    with FakeChatServer(lambda n, body: Reply(400, {"error": "image too large"})) as srv:
        ans = client(srv.url, max_retries=5).complete(CONTENT)
    assert ans.error == Failure.http_error and not ans.transient and ans.attempts == 1 and len(srv.requests) == 1
    assert "400" in ans.detail and "image too large" in ans.detail


def test_429_honours_retry_after():
    def behave(n, body):
        return Reply(429, {"error": "slow down"}, {"Retry-After": "1"}) if n == 0 else Reply(200, completion("fine"))

    with FakeChatServer(behave) as srv:
        ans = ChatClient(srv.url, "m", backoff_s=0.001, max_retries=2).complete(CONTENT)  # real sleep
    assert ans.text == "fine" and ans.attempts == 2
    assert srv.requests[1].at - srv.requests[0].at >= 0.95  # waited what the server asked, not the 1 ms backoff
    fake = Sleeps()
    with FakeChatServer(lambda n, body: Reply(429, b"{}", {"Retry-After": "7"})) as srv:
        ans = client(srv.url, max_retries=1, backoff_s=0.01, sleep=fake).complete(CONTENT)
    assert ans.error == Failure.rate_limited and fake == [7.0]


def test_timeouts_are_retried_then_reported():
    with FakeChatServer(say("late", delay_s=1.0)) as srv:
        ans = client(srv.url, timeout_s=0.2, max_retries=1, backoff_s=0.01).complete(CONTENT)
    assert ans.error == Failure.timeout and ans.transient and ans.attempts == 2 and len(srv.requests) == 2


class RawServer:
    """A loopback server that answers every connection with `send(conn)`, byte by byte if it likes."""

    def __init__(self, send):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/v1"
        self.send, self.stop = send, threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self):
        self.sock.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            with conn:
                conn.recv(1 << 16)
                try:
                    self.send(conn, self.stop)
                except OSError:  # the client hung up
                    pass

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def _drip(text: bytes):
    def send(conn, stop):
        for i in range(len(text)):
            if stop.wait(0.1):
                return
            conn.sendall(text[i:i + 1])
    return send


@pytest.mark.parametrize("where", ["headers", "body"])
def test_a_dripping_server_holds_a_request_no_longer_than_its_deadline(where):
    """One byte every 0.1 s is faster than any per-read timeout, yet a try ends at `timeout_s` from its start."""
    body = json.dumps(completion("a hand opens the jar " * 20)).encode()
    head = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: " + str(len(body)).encode()
    head += b"\r\n\r\n"
    if where == "headers":
        send = _drip(head + body)
    else:
        def send(conn, stop):
            conn.sendall(head)
            _drip(body)(conn, stop)
    with RawServer(send) as srv:
        started = time.monotonic()
        ans = client(srv.url, timeout_s=1.0, max_retries=0).complete(CONTENT)
        took = time.monotonic() - started
    assert ans.error == Failure.timeout and "no whole reply within 1 s" in ans.detail, ans
    assert took < 2.0, took


@pytest.mark.parametrize("length", [True, False])
def test_a_huge_reply_is_not_read_past_the_cap(length):
    """100 MB of reply (with a Content-Length or closed-delimited): read to the cap, then a failure, not retried."""
    from mpi_data.autolabel.server import MAX_REPLY_BYTES

    size = 100 << 20

    def send(conn, stop):
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                     + (f"Content-Length: {size}\r\n".encode() if length else b"Connection: close\r\n") + b"\r\n")
        chunk = b" " * (1 << 20)
        for _ in range(size >> 20):
            if stop.is_set():
                return
            conn.sendall(chunk)

    with RawServer(send) as srv:
        ans = client(srv.url, timeout_s=10.0, max_retries=2).complete(CONTENT)
    assert ans.error == Failure.malformed_response and ans.attempts == 1
    assert f"larger than {MAX_REPLY_BYTES:,} bytes" in ans.detail


def test_connection_refused_is_a_connection_failure():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: nothing listens there
    ans = client(f"http://user:hunter2@127.0.0.1:{port}/v1", max_retries=2, backoff_s=0.01).complete(CONTENT)
    assert ans.error == Failure.connection and ans.attempts == 3
    assert f"127.0.0.1:{port}" in ans.detail and "hunter2" not in ans.detail


@pytest.mark.parametrize("reply, reason", [
    (Reply(200, b"this is not json{"), Failure.malformed_response),
    (Reply(200, {"object": "chat.completion", "choices": []}), Failure.malformed_response),
    (Reply(200, {"choices": [{"message": {"content": 42}}]}), Failure.malformed_response),
    (Reply(200, completion("picks up the", finish_reason="length")), Failure.truncated),
])
def test_bad_replies_are_failures_not_retried(reply, reason):
    with FakeChatServer(lambda n, body: reply) as srv:
        ans = client(srv.url, max_retries=3).complete(CONTENT)
    assert ans.error == reason and ans.attempts == 1 and len(srv.requests) == 1


def test_content_parts_and_helpers():
    parts = [{"type": "text", "text": "opens "}, {"type": "text", "text": "a jar"}]
    body = {"choices": [{"message": {"content": parts}, "finish_reason": "stop"}]}
    with FakeChatServer(lambda n, b: Reply(200, body)) as srv:
        assert client(srv.url).complete(CONTENT).text == "opens a jar"
    assert chat_endpoint("http://h:8000/v1/") == "http://h:8000/v1/chat/completions"
    assert chat_endpoint("http://h/v1/chat/completions") == "http://h/v1/chat/completions"
    assert retry_after_s("3") == 3.0 and retry_after_s(None) is None and retry_after_s("soon") is None
    assert retry_after_s("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0


def test_concurrency_limit_is_reached_and_never_exceeded():
    s = make_sample(2, "train")
    reqs = [CaptionRequest(f"s{i}", "p", s.images["init"], s.images["final"]) for i in range(8)]
    # a long reply time, so all four client threads are surely in flight at once even on a loaded machine
    with FakeChatServer(say("ok", delay_s=1.0)) as srv:
        got = list(OpenAICaptioner(client(srv.url), concurrency=4).stream(reqs))
    assert sorted(r.sample_id for r, _ in got) == sorted(r.sample_id for r in reqs)
    assert all(a.text == "ok" for _, a in got)
    assert srv.peak == 4


def test_autolabel_through_a_server(source, tmp_path, monkeypatch):
    """End to end: replace mode, refusals recorded as failures, lineage without the key, validate passes."""
    monkeypatch.setenv("TEST_VLM_KEY", "sk-local")
    def behave(n, body):
        refuse = n % 5 == 0
        text = "I'm sorry, I can't help with that." if refuse else '"The image shows a hand picking up the cup."'
        return Reply(200, completion(text), delay_s=0.05)

    with FakeChatServer(behave) as srv:
        cfg = AutolabelConfig(src=source, out=tmp_path / "out", backend="openai", model="served-model", url=srv.url,
                              mode="replace", concurrency=3, api_key_env="TEST_VLM_KEY", max_retries=0)
        ticks = []
        result = autolabel(cfg, progress=lambda d, t: ticks.append((d, t)))
    assert srv.peak <= 3 and len(srv.requests) == 14
    assert {r.headers["Authorization"] for r in srv.requests} == {"Bearer sk-local"}
    assert ticks[0] == (0, 14) and ticks[-1] == (14, 14)
    assert result.caption_failures_by_reason == {"refused": 3} and result.captions_written == 11
    tag = result.caption_source
    assert tag.startswith("auto:served-model@") and len(tag.split("@")[1]) == 12
    out = tmp_path / "out"
    report = validate(out)
    assert report.ok, dict(report.errors)
    refused = {f.sample_id for f in result.failures}
    assert len(refused) == 3 and all(f.reason == "refused" and "sorry" in f.detail for f in result.failures)
    lines = [json.loads(x) for x in (out / "autolabel_failures.jsonl").read_text().splitlines()]
    assert {x["sample_id"] for x in lines} == refused
    parents = {r.sample_id: r for r in read_records(source / "manifest.parquet", TripletRecord)}
    for rec in read_records(out / "manifest.parquet", TripletRecord):
        old = parents[rec.sample_id]
        assert rec.text.human_caption == old.text.human_caption
        if rec.sample_id in refused:
            assert rec.text == old.text
        else:
            assert rec.text.caption == "a hand picking up the cup" and rec.text.caption_source == tag
    index = json.loads((out / "index.json").read_text())
    assert "sk-local" not in json.dumps(index) and "TEST_VLM_KEY" not in json.dumps(index["lineage"])
    by_source = index["lineage"]["counts"]["captions_by_source"]
    assert by_source == result.captions_by_source and by_source[tag] == 11 and sum(by_source.values()) == 14
    # the images went out as stored: every data URL decodes to a stored frame
    stored = {b for f in source.glob("parquet/*.parquet") for _, im in read_parquet_shard(f) for b in im.values()}
    sent = {base64.b64decode(p["image_url"]["url"].split(",", 1)[1]) for r in srv.requests
            for p in r.body["messages"][0]["content"] if p["type"] == "image_url"}
    assert sent <= stored and len(sent) == 28


@pytest.mark.parametrize("status", [301, 302, 303, 307, 308])
def test_a_redirect_is_not_followed_and_the_key_stays_with_the_named_host(status):
    """A server on 127.0.0.1 redirects to one on 127.0.0.2: nothing reaches the second host, the answer is a failure."""
    with FakeChatServer(say("from elsewhere"), host="127.0.0.2") as other:
        target = f"{other.url}/chat/completions"
        with FakeChatServer(lambda n, body: Reply(status, b"moved", {"Location": target})) as named:
            ans = client(named.url, api_key="sk-secret", max_retries=2).complete(CONTENT)
    assert other.requests == []
    assert len(named.requests) == 1 and named.requests[0].headers["Authorization"] == "Bearer sk-secret"
    assert ans.error == Failure.http_error and ans.text is None and ans.attempts == 1
    assert f"HTTP {status}: redirect to {target} not followed" in ans.detail and "sk-secret" not in ans.detail


def test_autolabel_stores_no_answer_from_a_redirect(source, tmp_path, monkeypatch):
    monkeypatch.setenv("TEST_VLM_KEY", "sk-local")
    with FakeChatServer(say("a caption from another host"), host="127.0.0.2") as other:
        moved = Reply(302, b"", {"Location": f"{other.url}/chat/completions"})
        with FakeChatServer(lambda n, body: moved) as named:
            cfg = AutolabelConfig(src=source, out=tmp_path / "out", backend="openai", model="served-model",
                                  url=named.url, mode="replace", concurrency=2, api_key_env="TEST_VLM_KEY")
            result = autolabel(cfg)
    assert other.requests == [] and len(named.requests) == 14
    assert result.captions_written == 0 and result.caption_failures_by_reason == {"http_error": 14}
    texts = {r.sample_id: r.text for r in read_records(source / "manifest.parquet", TripletRecord)}
    for rec in read_records(tmp_path / "out" / "manifest.parquet", TripletRecord):
        assert rec.text == texts[rec.sample_id]
