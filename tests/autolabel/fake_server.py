"""A loopback OpenAI-compatible chat-completions server that stands in for vLLM / SGLang / Ollama in tests.

`behave(n, body)` decides each reply from the request number (0, 1, ...) and its parsed JSON body and returns a
`Reply` (status, body, headers, delay before answering). The server records every request (body, headers, arrival
time, method, path) and the peak number of requests being handled at once. `host` picks the loopback address it
listens on (127.0.0.1, 127.0.0.2, ...), so a test can stand up two distinct hosts.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Reply:
    status: int = 200
    body: bytes | dict | None = None
    headers: dict = field(default_factory=dict)
    delay_s: float = 0.0


def completion(text: str, finish_reason: str = "stop") -> dict:
    choice = {"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish_reason}
    return {"id": "cmpl-1", "object": "chat.completion", "model": "served-model", "choices": [choice],
            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}}


def say(text: str, delay_s: float = 0.0) -> Callable[[int, dict], Reply]:
    return lambda n, body: Reply(200, completion(text), delay_s=delay_s)


@dataclass
class Seen:
    body: dict
    headers: dict
    at: float
    method: str = "POST"


class FakeChatServer:
    def __init__(self, behave: Callable[[int, dict], Reply], host: str = "127.0.0.1"):
        self.behave = behave
        self.requests: list[Seen] = []
        self.in_flight = 0
        self.peak = 0
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def do_POST(self):
                raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                with server._lock:
                    n = len(server.requests)
                    server.in_flight += 1
                    server.peak = max(server.peak, server.in_flight)
                    try:
                        body = json.loads(raw)
                    except ValueError:
                        body = {}
                    server.requests.append(Seen(body, dict(self.headers), time.monotonic(), self.command))
                try:
                    if self.path != "/v1/chat/completions":
                        reply = Reply(404, {"error": f"no route {self.path}"})
                    else:
                        reply = server.behave(n, body)
                    time.sleep(reply.delay_s)
                finally:
                    # counted out before the reply is sent: once the client has its answer it may send the next
                    # request, and that one must not find this one still counted as in flight
                    with server._lock:
                        server.in_flight -= 1
                data = reply.body if isinstance(reply.body, bytes) else json.dumps(reply.body).encode()
                try:
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for k, v in reply.headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)

            do_GET = do_POST  # a client that follows a redirect may turn the POST into a GET

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            request_queue_size = 256

        self.httpd = Server((host, 0), Handler)
        self.url = f"http://{host}:{self.httpd.server_address[1]}/v1"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> FakeChatServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
