"""The loader and the trainer reading a build from an object store (a local S3 endpoint) give what the folder gives."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from mpi_data.loader.config import LoaderConfig
from mpi_data.loader.dataset import TripletLoader, TripletStream
from mpi_data.loader.plan import list_shards, sample_ids
from tests.s3 import upload_folder


@pytest.fixture(scope="module")
def remote(builds, s3) -> str:
    url = f"{s3.bucket()}/build"
    upload_folder(builds("clips"), url)
    return url


def _batches(out, workers: int, **cfg) -> list[dict]:
    cfg = LoaderConfig(batch_size=4, shuffle_buffer=8, image_size=64, **cfg)
    return list(TripletLoader(TripletStream(out, "train", cfg), num_workers=workers))


def _same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) > 1
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
def test_batches_from_s3_are_the_local_batches(builds, remote, fmt):
    local = _batches(builds("clips"), 0, format=fmt)
    _same(_batches(remote, 0, format=fmt), local)
    assert local[0]["inputs"].dtype == torch.uint8 and local[0]["inputs"].float().std() > 0  # real pixels compared


def test_forked_workers_read_s3_after_the_parent_did(builds, remote):
    """The parent lists the shards through s3fs (its event loop thread is running) before the DataLoader forks its
    two workers; each worker must make its own file system and read the same bytes."""
    assert [s.entry for s in list_shards(remote, "train")] == [s.entry for s in list_shards(builds("clips"), "train")]
    assert sample_ids(remote, "train") == sample_ids(builds("clips"), "train")
    local = _batches(builds("clips"), 2, data_fraction=0.5)
    _same(_batches(remote, 2, data_fraction=0.5), local)
    assert len({sid for b in local for sid in b["sample_id"]}) == sum(len(b["sample_id"]) for b in local)


def _metrics(run) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("samples_per_s", "time_s", "elapsed_s")} for r in rows]


def test_train_cli_from_s3_matches_the_local_run(builds, remote, tmp_path):
    runner = CliRunner()
    args = ["--config", "pipelines/mpi-tiny.toml", "--max-steps", "2", "--batch-size", "4",
            "--effective-batch", "4"]
    res = runner.invoke(app, ["train", "--shards", remote, "--run-dir", str(tmp_path / "s3"), *args])
    assert res.exit_code == 0, res.output
    assert "trained 2/2 steps" in res.output
    res = runner.invoke(app, ["train", "--shards", str(builds("clips")), "--run-dir", str(tmp_path / "local"), *args])
    assert res.exit_code == 0, res.output
    assert _metrics(tmp_path / "s3") == _metrics(tmp_path / "local") != []


def test_train_cli_names_a_missing_build_url(s3, tmp_path):
    url = f"{s3.bucket()}/nothing"
    res = CliRunner().invoke(app, ["train", "--shards", url, "--config", "pipelines/mpi-tiny.toml",
                                   "--run-dir", str(tmp_path / "run"), "--max-steps", "1"])
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert f"{url}/index.json not found" in " ".join(res.output.split())
