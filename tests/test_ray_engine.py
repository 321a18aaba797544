"""Ray's token authentication (on by default since Ray 2.61) through `--engine ray`: a local Ray on a machine with no
~/.ray, a token cluster reached with the token from Ray's own file or RAY_AUTH_TOKEN, a cluster started with
RAY_AUTH_MODE=disabled reached when the user says so, and every mismatch as one line naming its fix. The commands
run as their own processes, each with the environment a user would have, since Ray reads these settings once per
process."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from mpi_data.ray_engine import refusal
from tests.conftest import VAL_FRACTION
from tests.ray_cluster import session_token, start_cluster
from tests.test_ingest import ROOT, _cli, tree_digest

AUTH_VARS = ("RAY_AUTH_TOKEN_PATH", "RAY_AUTH_TOKEN", "RAY_AUTH_MODE")


def user_env(home: Path, **ray: str) -> dict[str, str]:
    """This process's environment with a HOME of its own and only the given RAY_AUTH_* settings."""
    env = {k: v for k, v in os.environ.items() if k not in AUTH_VARS}
    return {**env, "HOME": str(home), **ray}


def run_ingest(synth, out: Path, env: dict, address: str | None = None) -> subprocess.CompletedProcess:
    args = ["ingest", str(synth.root), str(out), "--val-fraction", str(VAL_FRACTION), "--engine", "ray"]
    args += ["--ray-address", address] if address else []
    return subprocess.run(_cli(*args), cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 1, res.stdout + res.stderr
    text = res.stdout + res.stderr
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    assert "Traceback" not in text, text  # (Ray's native client may log a warning line of its own first)
    return errors[0]


def files_hold(out: Path, text: str) -> list[str]:
    return [p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and text.encode() in p.read_bytes()]


@pytest.fixture(scope="module")
def open_cluster():
    """A one-node cluster started with RAY_AUTH_MODE=disabled."""
    temp_dir = Path(tempfile.mkdtemp(prefix="ray-open-"))
    try:
        cluster = start_cluster(temp_dir, nodes=1, auth="disabled")
        yield cluster
        cluster.stop()
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)


# ---- the line for each mismatch, from this process's settings ------------------------------------------------------

@pytest.fixture
def no_auth_settings(tmp_path, monkeypatch):
    """This process with no RAY_AUTH_* setting and an empty HOME (no ~/.ray/auth_token)."""
    for name in AUTH_VARS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))


@pytest.mark.parametrize(("settings", "ray_message", "fix"), [
    ({}, "Token authentication is enabled on this client, but it has no token",
     "this machine has no Ray token: put the head node's token (`ray get-auth-token` there) in ~/.ray/auth_token"),
    ({"RAY_AUTH_TOKEN": "t0"}, "RPC error: InvalidAuthToken: Authentication token is missing or incorrect.",
     "it rejected this machine's token: use the head node's token"),
    ({"RAY_AUTH_MODE": "disabled"}, "RPC error: InvalidAuthToken: Authentication token is missing or incorrect.",
     "it uses token authentication and RAY_AUTH_MODE=disabled is set here: unset it"),
    ({"RAY_AUTH_TOKEN": "t0"}, "RPC error: Token authentication is enabled on this client, but it has no token or "
     "the cluster has token authentication disabled.", "set RAY_AUTH_MODE=disabled here too"),
])
def test_each_mismatch_names_its_own_fix(settings, ray_message, fix, no_auth_settings, monkeypatch):
    for name, value in settings.items():
        monkeypatch.setenv(name, value)
    line = refusal("10.0.0.1:6379", ray_message)
    assert line.startswith("the Ray cluster at 10.0.0.1:6379 refused this client: ") and fix in line
    assert "\n" not in line and "t0" not in line


def test_a_token_in_ray_token_file_counts_as_one(no_auth_settings, tmp_path):
    message = "RPC error: Token authentication is enabled on this client, but it has no token or the cluster ..."
    assert "has no Ray token" in refusal(None, message)
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text("x" * 64)
    assert "set RAY_AUTH_MODE=disabled here too" in refusal(None, message)


# ---- real Ray ------------------------------------------------------------------------------------------------------

def test_a_local_ray_on_a_machine_with_no_ray_folder(synth, builds, tmp_path):
    res = run_ingest(synth, tmp_path / "out", user_env(tmp_path / "home"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert tree_digest(tmp_path / "out") == tree_digest(builds("clips"))


@pytest.mark.parametrize("where", ["token_file", "env"])
def test_a_token_cluster_with_ray_own_token_and_no_trace_of_it(synth, builds, ray_cluster, tmp_path, where):
    token = session_token()
    home = tmp_path / "home"
    if where == "token_file":
        (home / ".ray").mkdir(parents=True)
        (home / ".ray" / "auth_token").write_text(token)
        env = user_env(home)
    else:
        home.mkdir()
        env = user_env(home, RAY_AUTH_TOKEN=token)
    out = tmp_path / "out"
    res = run_ingest(synth, out, env, ray_cluster.address)
    assert res.returncode == 0, res.stdout + res.stderr
    assert tree_digest(out) == tree_digest(builds("clips"))
    assert token not in res.stdout + res.stderr
    assert files_hold(out, token) == []


def test_a_token_cluster_refuses_a_client_without_its_token_in_one_line(synth, ray_cluster, tmp_path):
    no_token = error_line(run_ingest(synth, tmp_path / "a", user_env(tmp_path / "home"), ray_cluster.address))
    assert no_token == (f"error: the Ray cluster at {ray_cluster.address} refused this client: this machine has no "
                        "Ray token: put the head node's token (`ray get-auth-token` there) in ~/.ray/auth_token, in a "
                        "file RAY_AUTH_TOKEN_PATH names, or in RAY_AUTH_TOKEN; if the cluster was started with "
                        "RAY_AUTH_MODE=disabled, set RAY_AUTH_MODE=disabled here too")
    wrong = error_line(run_ingest(synth, tmp_path / "b", user_env(tmp_path / "home", RAY_AUTH_TOKEN="0" * 64),
                                  ray_cluster.address))
    assert "it rejected this machine's token" in wrong
    disabled = error_line(run_ingest(synth, tmp_path / "c", user_env(tmp_path / "home", RAY_AUTH_MODE="disabled"),
                                     ray_cluster.address))
    assert "RAY_AUTH_MODE=disabled is set here: unset it" in disabled


def test_a_cluster_without_auth_when_the_user_says_so(synth, builds, open_cluster, tmp_path):
    token_client = user_env(tmp_path / "home", RAY_AUTH_TOKEN_PATH=os.environ["RAY_AUTH_TOKEN_PATH"])
    line = error_line(run_ingest(synth, tmp_path / "a", token_client, open_cluster.address))
    assert line == (f"error: the Ray cluster at {open_cluster.address} refused this client: it has token "
                    "authentication disabled (started with RAY_AUTH_MODE=disabled): set RAY_AUTH_MODE=disabled here "
                    "too")
    res = run_ingest(synth, tmp_path / "out", user_env(tmp_path / "home", RAY_AUTH_MODE="disabled"),
                     open_cluster.address)
    assert res.returncode == 0, res.stdout + res.stderr
    assert tree_digest(tmp_path / "out") == tree_digest(builds("clips"))
