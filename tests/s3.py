"""A local S3 endpoint for the tests: moto's server in its own process, on a free loopback port.

`s3` (session fixture in conftest) starts it once, points the AWS variables of this process at it (s3fs and any
child process read them), and stops it at the end. `S3.bucket()` makes a fresh, empty bucket per test.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from dataclasses import dataclass, field


@dataclass
class S3:
    endpoint: str
    env: dict[str, str]  # what a child process needs in its environment to reach the endpoint
    _proc: subprocess.Popen = field(repr=False)

    def bucket(self) -> str:
        """A new empty bucket; returns its URL `s3://name`."""
        import s3fs

        name = f"t-{uuid.uuid4().hex[:12]}"
        s3fs.S3FileSystem(skip_instance_cache=True).mkdir(name)
        return f"s3://{name}"

    def stop(self) -> None:
        self._proc.terminate()
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3(timeout: float = 30.0) -> S3:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while True:
        try:
            urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=1).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"moto server did not start on {endpoint}") from None
            time.sleep(0.05)
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": endpoint}
    return S3(endpoint, env, proc)


def upload_folder(local, url: str) -> None:
    """Copy a local folder to `url` (a test's way of putting a synthetic root into a bucket)."""
    import fsspec

    fs, path = fsspec.core.url_to_fs(url)
    fs.put(str(local).rstrip("/") + "/", path.rstrip("/") + "/", recursive=True)

