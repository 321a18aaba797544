"""Caption backend for any OpenAI-compatible chat-completions server that takes images (vLLM, SGLang, Ollama, ...).

One request per sample: a user message with the images as base64 data URLs in `image_url` parts, then the prompt.
At most `concurrency` requests are in flight (a thread pool; the standard library's `urllib`, no client package).
A 429, a 5xx, a timeout or a connection error is retried up to `max_retries` times with exponential backoff and
jitter, waiting at least what a `Retry-After` header asks; any other 4xx and a malformed reply are not retried.

Each try has a deadline for the whole exchange, `timeout_s` from the first byte sent to the last byte of the reply
(connection, headers and body), kept by a watchdog that shuts the socket down when it passes, so a server that
drips a byte a second cannot hold a request for longer; a reply larger than MAX_REPLY_BYTES is not read past that
size and fails as `malformed_response` (not retried), so one reply cannot take the memory of the run.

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

MAX_REPLY_BYTES = 1 << 20
"""Largest reply read: a chat completion of a caption is a few KB, an error page a few hundred."""
MAX_BACKOFF_S = 60.0
MAX_RETRY_AFTER_S = 600.0
LOOPBACK = {"localhost", "127.0.0.1", "::1"}


class _Elsewhere(Exception):
    """A reply that came from another URL than the endpoint."""


class _TooLarge(Exception):
    """A reply past MAX_REPLY_BYTES."""


class _Late(Exception):
    """The deadline of the try passed before the whole reply came."""


class _Deadline:
    """The deadline of one try: `watch(sock)` registers the connection's socket, which is shut down when the
    deadline passes (then, or at once if it already has); `passed` says whether it did."""

    def __init__(self, seconds: float):
        self.passed, self._sock, self._lock = False, None, threading.Lock()
        self._timer = threading.Timer(seconds, self._expire)
        self._timer.daemon = True
        self._timer.start()

    def watch(self, sock: socket.socket) -> None:
        with self._lock:
            self._sock = sock
            if self.passed:
                _shut(sock)

    def _expire(self) -> None:
        with self._lock:
            self.passed = True
            if self._sock is not None:
                _shut(self._sock)

    def cancel(self) -> None:
        self._timer.cancel()


def _shut(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)  # a blocked read returns at once; the response closes the socket itself
    except OSError:
        pass


def _watched(base: type[http.client.HTTPConnection]) -> type:
    class Watched(base):
        """A connection that hands its socket to the request's deadline once connected."""

        def __init__(self, *args, deadline: _Deadline, **kwargs):
            super().__init__(*args, **kwargs)
            self._deadline = deadline

        def connect(self):
            super().connect()
            self._deadline.watch(self.sock)

    return Watched


_WatchedHTTP, _WatchedHTTPS = _watched(http.client.HTTPConnection), _watched(http.client.HTTPSConnection)


class _DeadlineHTTP(urllib.request.HTTPHandler):
    def http_open(self, req):
        return self.do_open(_WatchedHTTP, req, deadline=req.deadline)


class _DeadlineHTTPS(urllib.request.HTTPSHandler):
    def https_open(self, req):
        return self.do_open(_WatchedHTTPS, req, context=self._context, deadline=req.deadline)


def _read_capped(f) -> bytes:
    data = f.read(MAX_REPLY_BYTES + 1)
    if len(data) > MAX_REPLY_BYTES:
        raise _TooLarge()
    return data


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
        self._opener = urllib.request.build_opener(_NoRedirect, _DeadlineHTTP, _DeadlineHTTPS, *handlers)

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
            except _TooLarge:
                return Answer(error=Failure.malformed_response, detail=f"reply larger than {MAX_REPLY_BYTES:,} bytes: "
                              "not read further", attempts=attempt + 1)
            except _Late:
                error, detail = Failure.timeout, f"no whole reply within {self.timeout_s:g} s"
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
        req.deadline = deadline = _Deadline(self.timeout_s)
        try:
            with self._opener.open(req, timeout=self.timeout_s) as resp:
                if resp.geturl() != self.endpoint:  # no handler here follows redirects; never store a foreign answer
                    raise _Elsewhere(resp.geturl())
                reply = resp.status, dict(resp.headers), _read_capped(resp)
        except urllib.error.HTTPError as e:
            with e:
                reply = e.code, dict(e.headers or {}), _read_capped(e) if e.fp is not None else b""
        except (_Elsewhere, _TooLarge):
            raise
        except Exception:
            if deadline.passed:  # whatever the shut-down socket made of it (a reset, an incomplete read)
                raise _Late() from None
            raise
        finally:
            deadline.cancel()
        if deadline.passed:  # the socket was shut while the body was read: what came is not the whole reply
            raise _Late()
        return reply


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
