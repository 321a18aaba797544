"""The whole path past one machine: a synthetic root uploaded to a bucket of the local S3 endpoint → `ingest
--engine ray` on the two-node Ray cluster from s3:// to s3:// → `validate` → `train` a few steps from s3://.
The build in the bucket is byte for byte the local build of the same recipe."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.cli_run import cli_here
from tests.conftest import VAL_FRACTION
from tests.s3 import upload_folder

REPO = Path(__file__).resolve().parents[1]


def _objects(url: str) -> dict[str, str]:
    import s3fs

    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    base = url.removeprefix("s3://").rstrip("/")
    return {p[len(base) + 1:]: hashlib.sha256(fs.cat_file(p)).hexdigest() for p in fs.find(base)}


def _files(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cli(*args: str, env: dict, here: bool = False) -> subprocess.CompletedProcess:
    """The command in a process of its own, or (`here`) in this one when a process proves nothing more."""
    import os

    if here:
        res = cli_here(args, env)
    else:
        res = subprocess.run([sys.executable, "-m", "cli", *args], cwd=REPO, capture_output=True, text=True,
                             timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1", **env})
    assert res.returncode == 0, f"{args}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr
    return res


def test_s3_root_to_s3_build_on_ray_then_validate_and_train_from_s3(s3, ray_cluster, synth, builds, tmp_path):
    bucket = s3.bucket()
    upload_folder(synth.root, f"{bucket}/ego4d")
    out = f"{bucket}/builds/fho"
    env = {"MPI_DATA_STAGING": str(tmp_path / "staging")}
    _cli("ingest", f"{bucket}/ego4d", out, "--val-fraction", str(VAL_FRACTION), "--engine", "ray",
         "--ray-address", ray_cluster.address, env=env)
    assert _objects(out) == _files(builds("clips"))

    res = _cli("validate", out, env=env, here=True)
    assert f"{out} is valid" in " ".join((res.stdout + res.stderr).split())

    run = tmp_path / "run"
    res = _cli("train", "--shards", out, "--config", "pipelines/mpi-tiny.toml", "--run-dir", str(run), "--max-steps",
               "2", "--batch-size", "2", "--effective-batch", "2", "--num-workers", "0", "--device", "cpu", env=env,
               here=True)
    losses = [m["loss"] for m in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if "loss" in m]
    assert "trained 2/2 steps" in " ".join((res.stdout + res.stderr).split())
    assert losses and all(x == x and abs(x) < 1e6 for x in losses)  # finite losses
