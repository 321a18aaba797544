"""Caption backend for any OpenAI-compatible chat-completions server that takes images (vLLM, SGLang, Ollama, ...).

One request per sample: a user message with the images as base64 data URLs in `image_url` parts, then the prompt.
At most `concurrency` requests are in flight (a thread pool; the standard library's `urllib`, no client package).
A 429, a 5xx, a timeout or a connection error is retried up to `max_retries` times with exponential backoff and
jitter, waiting at least what a `Retry-After` header asks; any other 4xx and a malformed reply are not retried.

Redirects are never followed: a 3xx is an `http_error` failure naming where it pointed, so the key (sent only in
the `Authorization` header) goes to the host the user named and to no other, and every stored answer came from that
endpoint (a reply from any other URL is refused as well).
"""

from __future__ import annotations

import email.utils
import http.client
import json
import logging
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait

from mpi_data.autolabel.backend import Answer, CaptionRequest
from mpi_data.autolabel.captions import Failure
from mpi_data.autolabel.images import data_url, request_images

log = logging.getLogger(__name__)

MAX_BACKOFF_S = 60.0
MAX_RETRY_AFTER_S = 600.0
LOOPBACK = {"localhost", "127.0.0.1", "::1"}


class _Elsewhere(Exception):
    """A reply that came from another URL than the endpoint."""


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """Turns every redirect into the 3xx `HTTPError` it is, instead of re-sending the request (and key) elsewhere."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        return None


def chat_endpoint(url: str) -> str:
    """`http://host:8000/v1` -> `http://host:8000/v1/chat/completions` (a full endpoint URL is kept)."""
    url = url.rstrip("/")
    return url if url.endswith("/chat/completions") else f"{url}/chat/completions"


def retry_after_s(value: str | None) -> float | None:
    """Seconds from a Retry-After header: a number of seconds or an HTTP date."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


class ChatClient:
    """Posts chat-completions requests with retries; `complete` never raises for a server's behaviour."""

    def __init__(self, url: str, model: str, *, api_key: str | None = None, timeout_s: float = 60.0,
                 max_retries: int = 4, backoff_s: float = 1.0, max_backoff_s: float = MAX_BACKOFF_S,
                 sleep: Callable[[float], None] = time.sleep, seed: int | None = None):
        parts = urllib.parse.urlsplit(chat_endpoint(url))
        # user:password@ in the URL is dropped: keys come from the environment, and messages never show them
        self.endpoint = parts._replace(netloc=parts.netloc.rpartition("@")[2]).geturl()
        self.model = model
        self.api_key = api_key
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.sleep = sleep
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        host = urllib.parse.urlsplit(self.endpoint).hostname or ""
        # a proxy from the environment must not capture a server on this machine
        handlers = [urllib.request.ProxyHandler({})] if host in LOOPBACK or host.startswith("127.") else []
        self._opener = urllib.request.build_opener(_NoRedirect, *handlers)

    @classmethod
    def from_config(cls, cfg) -> ChatClient:
        return cls(cfg.url, cfg.model, api_key=os.environ.get(cfg.api_key_env) or None, timeout_s=cfg.timeout_s,
                   max_retries=cfg.max_retries, backoff_s=cfg.retry_backoff_s)

    def payload(self, content: list[dict], max_tokens: int, temperature: float) -> bytes:
        body = {"model": self.model, "messages": [{"role": "user", "content": content}],
                "max_tokens": max_tokens, "temperature": temperature, "stream": False}
        return json.dumps(body).encode()

    def complete(self, content: list[dict], max_tokens: int = 48, temperature: float = 0.0) -> Answer:
        data = self.payload(content, max_tokens, temperature)
        error, detail = Failure.connection, ""
        for attempt in range(self.max_retries + 1):
            wait_at_least = 0.0
            try:
                status, headers, body = self._post(data)
            except _Elsewhere as e:
                return Answer(error=Failure.http_error, detail=f"reply came from {e}, not {self.endpoint}: refused",
                              attempts=attempt + 1)
            except (TimeoutError, socket.timeout) as e:
                error, detail = Failure.timeout, f"no reply within {self.timeout_s:g} s ({e})"
            except urllib.error.URLError as e:
                if isinstance(e.reason, (TimeoutError, socket.timeout)):
                    error, detail = Failure.timeout, f"no connection within {self.timeout_s:g} s"
                else:
                    error, detail = Failure.connection, f"{self.endpoint}: {e.reason}"
            except (ConnectionError, http.client.HTTPException, OSError) as e:
                error, detail = Failure.connection, f"{self.endpoint}: {type(e).__name__}: {e}"
            else:
                if 200 <= status < 300:
                    return _parse(body, attempt + 1)
                excerpt = body[:200].decode("utf-8", "replace")
                if 300 <= status < 400:
                    where = headers.get("Location") or headers.get("location") or "nowhere"
                    return Answer(error=Failure.http_error, detail=f"HTTP {status}: redirect to {where[:200]} not "
                                  f"followed (the key is sent to {self.endpoint} only)", attempts=attempt + 1)
                if status == 429 or status >= 500:
                    error = Failure.rate_limited if status == 429 else Failure.server_error
                    detail = f"HTTP {status}: {excerpt}"
                    wait_at_least = retry_after_s(headers.get("Retry-After")) or 0.0
                else:
                    return Answer(error=Failure.http_error, detail=f"HTTP {status}: {excerpt}", attempts=attempt + 1)
            if attempt == self.max_retries:
                return Answer(error=error, detail=f"{detail} (after {attempt + 1} tries)", attempts=attempt + 1)
            self.sleep(max(self.backoff_delay(attempt), min(wait_at_least, MAX_RETRY_AFTER_S)))
        raise AssertionError("unreachable")

    def backoff_delay(self, attempt: int) -> float:
        """backoff_s * 2**attempt, capped, with jitter: uniform in [half, all] of it."""
        base = min(self.max_backoff_s, self.backoff_s * 2**attempt)
        with self._rng_lock:
            return base * (0.5 + 0.5 * self._rng.random())

    def _post(self, data: bytes) -> tuple[int, dict, bytes]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(self.endpoint, data=data, headers=headers, method="POST")
        try:
            with self._opener.open(req, timeout=self.timeout_s) as resp:
                if resp.geturl() != self.endpoint:  # no handler here follows redirects; never store a foreign answer
                    raise _Elsewhere(resp.geturl())
                return resp.status, dict(resp.headers), resp.read()
        except urllib.error.HTTPError as e:
            with e:
                return e.code, dict(e.headers or {}), e.read() or b""


def _parse(body: bytes, attempts: int) -> Answer:
    try:
        obj = json.loads(body)
        choice = obj["choices"][0]
        content = choice["message"].get("content")
    except (ValueError, KeyError, IndexError, TypeError, AttributeError) as e:
        return Answer(error=Failure.malformed_response,
                      detail=f"{type(e).__name__}: {body[:200].decode('utf-8', 'replace')}", attempts=attempts)
    if isinstance(content, list):  # some servers answer in content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if content is not None and not isinstance(content, str):
        return Answer(error=Failure.malformed_response, detail=f"content is {type(content).__name__}",
                      attempts=attempts)
    if choice.get("finish_reason") == "length":
        return Answer(error=Failure.truncated, detail=(content or "")[:200], attempts=attempts)
    return Answer(text=content or "", attempts=attempts)


class OpenAICaptioner:
    """Captions through a `ChatClient`, `concurrency` requests at a time, answers yielded as they arrive."""

    def __init__(self, client: ChatClient, *, image_mode: str = "pair", concurrency: int = 8, max_tokens: int = 48,
                 temperature: float = 0.0):
        self.client = client
        self.image_mode = image_mode
        self.concurrency = concurrency
        self.max_tokens = max_tokens
        self.temperature = temperature

    def content(self, r: CaptionRequest) -> list[dict]:
        images = request_images(r.init, r.final, self.image_mode)
        return [*({"type": "image_url", "image_url": {"url": data_url(b)}} for b in images),
                {"type": "text", "text": r.prompt}]

    def _one(self, r: CaptionRequest) -> Answer:
        try:
            return self.client.complete(self.content(r), self.max_tokens, self.temperature)
        except Exception as e:  # noqa: BLE001 - e.g. an image that does not decode: a finding for this sample
            log.warning("request for %s failed: %r", r.sample_id, e)
            return Answer(error=Failure.model_error, detail=f"{type(e).__name__}: {e}"[:300])

    def stream(self, requests: Iterable[CaptionRequest]) -> Iterator[tuple[CaptionRequest, Answer]]:
        pool = ThreadPoolExecutor(self.concurrency, thread_name_prefix="autolabel-http")
        pending: dict[Future, CaptionRequest] = {}
        try:
            for r in requests:
                pending[pool.submit(self._one, r)] = r
                # a bounded queue: images of at most 2 x concurrency samples are held at once
                while len(pending) >= 2 * self.concurrency:
                    yield from self._drain(pending)
            while pending:
                yield from self._drain(pending)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    @staticmethod
    def _drain(pending: dict[Future, CaptionRequest]) -> Iterator[tuple[CaptionRequest, Answer]]:
        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        for f in done:
            yield pending.pop(f), f.result()

    def close(self) -> None:
        pass
