"""autolabel from and to an object store (a local S3 endpoint), against the loopback chat server.

s3 -> s3 writes the bytes local -> local writes (index.json and README.md differ only by the parent they name), a
rerun is up to date, the folder checks hold for a bucket prefix, and an upload killed before index.json is never
seen as a finished build and finishes on the rerun.
"""

from __future__ import annotations

import hashlib
import json

import fsspec
import pytest
from typer.testing import CliRunner

from cli import app
from mpi_data.autolabel import AutolabelConfig, autolabel
from mpi_data.outputs import OutputExists
from mpi_data.shards.index import BadIndex, read_index
from mpi_data.shards.validate import validate
from mpi_data.storage import files_under, location, staging
from tests.autolabel.fake_server import FakeChatServer, Reply, completion
from tests.s3 import upload_folder

NAMED = ("index.json", "README.md")  # the two files that name the parent


def _answer(n: int, body: dict) -> Reply:
    """A caption that depends on the request only (its prompt and images), never on arrival order."""
    digest = hashlib.sha256(json.dumps(body["messages"], sort_keys=True).encode()).hexdigest()[:6]
    return Reply(200, completion(f"The hand moves object {digest}."))


@pytest.fixture
def staged(tmp_path, monkeypatch):
    monkeypatch.setenv("MPI_DATA_STAGING", str(tmp_path / "staging"))
    return tmp_path / "staging"


@pytest.fixture
def server():
    with FakeChatServer(_answer) as srv:
        yield srv


def _cfg(src, out, srv, **kw) -> AutolabelConfig:
    kw = {"mode": "replace", **kw}
    return AutolabelConfig(src=src, out=out, backend="openai", model="served-model", url=srv.url, concurrency=2,
                           max_retries=0, **kw)


def _remote_files(url: str) -> dict[str, bytes]:
    fs, path = fsspec.core.url_to_fs(url)
    fs.invalidate_cache()
    return {f[len(path) + 1:]: fs.cat_file(f) for f in fs.find(path)}


def _same_build(remote: dict[str, bytes], local, src_url: str, src_local) -> None:
    built = [n for n in files_under(local) if not n.startswith(".work/")]  # the answer caches stay local
    assert sorted(remote) == built
    for name in built:
        data = (local / name).read_bytes()
        if name in NAMED:
            data = data.replace(str(src_local.resolve()).encode(), src_url.encode())
        assert remote[name] == data, name


def test_s3_to_s3_writes_the_local_bytes_and_reruns_up_to_date(source, s3, server, staged, tmp_path):
    local = autolabel(_cfg(source, tmp_path / "local", server))
    asked = len(server.requests)
    assert local.captions_written == 14 and asked == 14
    src = f"{s3.bucket()}/src"
    upload_folder(source, src)
    out = f"{s3.bucket()}/labelled"

    result = autolabel(_cfg(src, out, server))
    assert result.out == out and not result.up_to_date and result.computed == 14
    assert result.captions_by_source == local.captions_by_source
    _same_build(_remote_files(out), tmp_path / "local", src, source)
    assert validate(out).ok and read_index(out).model_dump()["lineage"]["parent"] == src
    left = files_under(staging(out))
    assert left and all(n.startswith(".work/cache/") for n in left)  # outputs gone, answers kept

    again = autolabel(_cfg(src, out, server))
    assert again.up_to_date and again.computed == 0 and len(server.requests) == 28
    assert again.captions_by_source == result.captions_by_source
    res = CliRunner().invoke(app, ["autolabel", src, out, "--backend", "openai", "--url", server.url, "--model",
                                   "served-model", "--mode", "replace"])
    assert res.exit_code == 0 and f"{out} is already labelled with this configuration" in res.output, res.output
    assert len(server.requests) == 28


def test_the_folder_checks_hold_for_a_bucket_prefix(source, s3, server, staged):
    src = f"{s3.bucket()}/src"
    upload_folder(source, src)
    out = f"{s3.bucket()}/labelled"
    first = autolabel(_cfg(src, out, server)).lineage["autolabel"]
    with pytest.raises(OutputExists, match=rf"^{out} holds a build of another config or parent; pass --overwrite"):
        autolabel(_cfg(src, out, server, mode="add"))
    before = len(server.requests)
    added = autolabel(_cfg(src, out, server, mode="add", overwrite=True))
    assert len(server.requests) == before  # same prompt and model: every answer came from the cache
    lineage = read_index(out).model_dump()["lineage"]
    assert lineage["autolabel"] == added.lineage["autolabel"] != first and lineage["autolabel"]["mode"] == "add"
    assert validate(out).ok

    other = f"{s3.bucket()}/mine"
    fs, path = fsspec.core.url_to_fs(other)
    fs.pipe_file(f"{path}/notes.txt", b"keep me")
    for overwrite in (False, True):  # --overwrite replaces a build of ours, never what someone else put there
        with pytest.raises(OutputExists, match=rf"^{other} is not empty and holds no mpi-data build \(notes.txt"):
            autolabel(_cfg(src, other, server, overwrite=overwrite))
    assert _remote_files(other) == {"notes.txt": b"keep me"}

    with pytest.raises(ValueError, match="would hold or replace the source"):
        autolabel(_cfg(src, src.rsplit("/", 1)[0], server))


def test_an_upload_killed_before_the_index_is_no_build_and_the_rerun_finishes(source, s3, server, staged,
                                                                               monkeypatch, tmp_path):
    src = f"{s3.bucket()}/src"
    upload_folder(source, src)
    out = f"{s3.bucket()}/labelled"
    fs = location(out).fs  # the cached instance every upload of this process goes through
    put = fs.put_file

    def killed_at_the_index(lpath, rpath, *args, **kw):
        if str(rpath).endswith("index.json"):
            raise KeyboardInterrupt
        return put(lpath, rpath, *args, **kw)

    monkeypatch.setattr(fs, "put_file", killed_at_the_index)
    with pytest.raises(KeyboardInterrupt):
        autolabel(_cfg(src, out, server))
    monkeypatch.setattr(fs, "put_file", put)
    uploaded = _remote_files(out)
    assert "manifest.parquet" in uploaded and "index.json" not in uploaded
    with pytest.raises(BadIndex, match="is not a finished mpi-data build"):
        read_index(out)
    assert not validate(out).ok

    asked = len(server.requests)
    result = autolabel(_cfg(src, out, server))
    assert len(server.requests) == asked and not result.up_to_date
    reference = autolabel(_cfg(source, tmp_path / "local", server))
    _same_build(_remote_files(out), tmp_path / "local", src, source)
    assert reference.captions_by_source == result.captions_by_source
