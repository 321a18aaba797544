"""A build read from an object store (a local S3 endpoint): the same checks, reports and errors as from its folder."""

from __future__ import annotations

import json
import shutil

import fsspec
import pytest

from mpi_data.report.inspect import inspect
from mpi_data.shards.index import BadIndex, CorruptShard, read_index
from mpi_data.shards.read import read_samples, read_shard
from mpi_data.shards.validate import validate
from tests.s3 import upload_folder


@pytest.fixture(scope="module")
def remote(builds, s3) -> str:
    """The clips build, uploaded once for the read-only tests of this module."""
    url = f"{s3.bucket()}/build"
    upload_folder(builds("clips"), url)
    return url


def _report(out) -> tuple[dict, dict, dict]:
    r = validate(out)
    return dict(r.errors), dict(r.checked), dict(r.not_run)


def _flip(data: bytes) -> bytes:
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    return bytes(flipped)


def test_validate_from_s3_gives_the_local_report(builds, remote):
    local = _report(builds("clips"))
    assert local[0] == {}
    assert _report(remote) == local
    assert read_index(remote) == read_index(builds("clips"))


def test_validate_and_inspect_cli_take_a_url(remote, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["validate", remote])
    assert res.exit_code == 0 and f"{remote} is valid" in res.output, res.output
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["inspect", remote, "--n", "2"])
    assert res.exit_code == 0 and (tmp_path / "inspect.png").stat().st_size > 0, res.output


def test_a_flipped_byte_in_the_bucket_fails_like_on_disk(builds, s3, tmp_path):
    local = tmp_path / "out"
    shutil.copytree(builds("clips"), local)
    entry = next(s for s in read_index(local).shards if s.format == "parquet")
    (local / entry.file).write_bytes(_flip((local / entry.file).read_bytes()))
    url = f"{s3.bucket()}/build"
    upload_folder(local, url)

    with pytest.raises(CorruptShard) as on_disk:
        read_shard(local, entry)
    with pytest.raises(CorruptShard) as in_bucket:
        read_samples(url, entry)
    assert str(in_bucket.value) == str(on_disk.value) == (
        f"{entry.file}: sha256 differs from index.json (the file changed after the build)")
    assert _report(url) == _report(local)
    assert "files" in _report(url)[0]


def test_samples_from_s3_are_the_local_samples(builds, remote):
    for entry in read_index(remote).shards:
        assert read_samples(remote, entry) == read_samples(builds("clips"), entry)


def test_a_missing_object_is_named_by_its_url(builds, s3):
    url = f"{s3.bucket()}/build"
    upload_folder(builds("clips"), url)
    entry = read_index(url).shards[0]
    fs, path = fsspec.core.url_to_fs(f"{url}/{entry.file}")
    fs.rm(path)
    with pytest.raises(CorruptShard, match=rf"^{url}/{entry.file}: not found$"):
        read_shard(url, entry)
    errors = validate(url).errors
    assert errors["files"] == [f"{entry.file}: listed in index.json but missing"]

    fs.rm(fs._strip_protocol(f"{url}/index.json"))
    with pytest.raises(BadIndex, match=rf"^{url}/index.json not found: {url} is not a finished mpi-data build$"):
        read_index(url)


def test_a_stray_shard_in_the_bucket_is_found(builds, s3):
    url = f"{s3.bucket()}/build"
    upload_folder(builds("clips"), url)
    entry = next(s for s in read_index(url).shards if s.format == "wds")
    fs, path = fsspec.core.url_to_fs(f"{url}/wds/extra-000000.tar")
    fs.pipe_file(path, (builds("clips") / entry.file).read_bytes())
    assert validate(url).errors["files"] == ["wds/extra-000000.tar is not listed in index.json"]


def test_inspect_from_s3_draws_the_local_sheet(builds, remote, tmp_path):
    assert inspect(remote, tmp_path / "s3.png", n=4) == inspect(builds("clips"), tmp_path / "local.png", n=4) == 4
    assert (tmp_path / "s3.png").read_bytes() == (tmp_path / "local.png").read_bytes()


def test_an_edited_index_in_the_bucket_is_refused_with_its_url(builds, s3):
    url = f"{s3.bucket()}/build"
    upload_folder(builds("clips"), url)
    index = json.loads((builds("clips") / "index.json").read_text())
    index["shards"][0]["file"] = "parquet/../../elsewhere.parquet"
    fs, path = fsspec.core.url_to_fs(f"{url}/index.json")
    fs.pipe_file(path, json.dumps(index).encode())
    with pytest.raises(BadIndex, match=rf"^{url}/index.json: shards.0: file 'parquet/../../elsewhere.parquet' is not "
                                       "a plain name"):
        read_index(url)
