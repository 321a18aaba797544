"""`validate` catches each way a build can be damaged, and passes an intact one."""

from __future__ import annotations

import io
import json
import shutil
import tarfile

import pyarrow.parquet as pq
import pytest

from mpi_data.shards.validate import validate


@pytest.fixture
def build(builds, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(builds("clips"), out)
    return out


def shard(out, fmt, split="train"):
    index = json.loads((out / "index.json").read_text())
    return out / next(s["file"] for s in index["shards"] if s["format"] == fmt and s["split"] == split)


def failed(out) -> set[str]:
    report = validate(out)
    return {k for k, v in report.errors.items() if v}


def test_intact_build_is_valid(build):
    assert failed(build) == set()


def test_flipped_bytes_in_a_parquet_shard(build):
    p = shard(build, "parquet")
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    assert "files" in failed(build)


def test_truncated_tar(build):
    p = shard(build, "wds")
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    assert "files" in failed(build)


def test_a_row_removed(build):
    p = shard(build, "parquet")
    table = pq.read_table(p)
    pq.write_table(table.slice(1), p)
    errs = failed(build)
    assert {"files", "formats", "index"} <= errs


def _rewrite_tar(p, edit):
    members = []
    with tarfile.open(p) as t:
        for m in t.getmembers():
            members.append((m, t.extractfile(m).read()))
    with tarfile.open(p, "w") as t:
        done = False
        for m, data in members:
            if not done and m.name.endswith(".json"):
                data, done = edit(data), True
                m.size = len(data)
            t.addfile(m, io.BytesIO(data))


def test_a_wrong_box(build):
    def edit(data: bytes) -> bytes:
        rec = json.loads(data)
        rec["trans"]["boxes"][0]["x1"] = 500.0  # past the 224 image
        return json.dumps(rec).encode()

    _rewrite_tar(shard(build, "wds"), edit)
    errs = failed(build)
    assert {"boxes", "formats", "files"} <= errs


def test_an_image_of_the_wrong_size(build):
    def edit(data: bytes) -> bytes:
        rec = json.loads(data)
        rec["geometry"]["size"] = [200, 224]
        return json.dumps(rec).encode()

    _rewrite_tar(shard(build, "wds"), edit)
    assert "images" in failed(build)


def test_unlisted_shard_file(build):
    p = shard(build, "parquet")
    shutil.copy(p, p.with_name("train-00099-of-00099.parquet"))
    assert "files" in failed(build)


def test_manifest_drift_and_missing_shard(build):
    shard(build, "wds").unlink()
    assert "files" in failed(build)
    m = pq.read_table(build / "manifest.parquet")
    pq.write_table(m.slice(0, m.num_rows - 1), build / "manifest.parquet")
    assert "manifest" in failed(build)
