"""A real two-node Ray cluster on this machine for the `--engine ray` tests: `ray start --head` and a second
`ray start --address`, one CPU each, started on first use and stopped at the end of the session.

Every address is on the loopback interface. Ray turns `127.0.0.1` into the machine's outward address (its
`resolve_ip_for_localhost`), so the nodes use `127.0.0.2`, which is loopback as well but not rewritten. Each
`ray start` runs in a session of its own, and its daemons (GCS, raylet, workers) stay in that process group:
stopping kills those groups, and no other Ray on the machine.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

HOST = "127.0.0.2"
REPO = Path(__file__).resolve().parents[1]
OBJECT_STORE_BYTES = 200 * 1024 * 1024


@dataclass
class RayCluster:
    address: str
    temp_dir: Path
    groups: list[int] = field(default_factory=list)

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pgid in self.groups:
                try:
                    os.killpg(pgid, sig)
                except ProcessLookupError:
                    pass
            time.sleep(1.0 if sig == signal.SIGTERM else 0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _ray_start(args: list[str], env: dict) -> int:
    ray = Path(sys.executable).with_name("ray")
    proc = subprocess.Popen([str(ray), "start", *args, "--num-cpus=1", "--disable-usage-stats",
                             f"--object-store-memory={OBJECT_STORE_BYTES}", f"--node-ip-address={HOST}"],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    out, _ = proc.communicate(timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"ray start {' '.join(args)} failed:\n{out}")
    return proc.pid  # the process group its daemons stay in


def start_cluster(temp_dir: Path, nodes: int = 2) -> RayCluster:
    port = _free_port()
    # workers import the package from this checkout; no usage report; no token authentication, which a head node
    # otherwise turns on when a local `ray.init()` has left a token in ~/.ray (the second node then cannot join)
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}
    cluster = RayCluster(f"{HOST}:{port}", temp_dir)
    try:
        cluster.groups.append(_ray_start(["--head", f"--port={port}", "--include-dashboard=false",
                                          f"--temp-dir={temp_dir}"], env))
        for _ in range(nodes - 1):
            cluster.groups.append(_ray_start([f"--address={cluster.address}"], env))
    except BaseException:
        cluster.stop()
        raise
    return cluster


@pytest.fixture(scope="session")
def ray_cluster(s3):
    # after the S3 endpoint: the nodes keep the environment they start with, and their workers reach the endpoint
    # a short folder of its own: Ray's socket paths must stay under the 107 bytes of a Unix socket name
    temp_dir = Path(tempfile.mkdtemp(prefix="ray-test-"))
    try:
        cluster = start_cluster(temp_dir)
        yield cluster
        cluster.stop()
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)
