"""Reading shards in `mpi_data.shards.read`: the one tar reader (`iter_tar_samples`: its plain-ustar fast path gives
the samples webdataset's reader gives, and hands what it does not handle - extended headers, long names, damaged
archives - to webdataset), and `read_rows`, the rows the training loader reads."""

from __future__ import annotations

import hashlib
import io
import tarfile

import pytest

from mpi_data.shards.index import CorruptShard, ShardEntry
from mpi_data.shards.read import _NotPlain, _plain_members, _wds_tar_samples, iter_tar_samples, read_rows
from mpi_data.shards.writer import parquet_name, wds_name, write_parquet_shard, write_wds_shard
from tests.loader.test_dataset import _sample


def _same(data: bytearray) -> list[dict]:
    ours = list(iter_tar_samples(data))
    assert ours == list(_wds_tar_samples(data))
    return ours


def test_our_shards_read_as_webdataset_reads_them(tmp_path):
    info = write_wds_shard(tmp_path, wds_name("train", 0), "train", [_sample(i) for i in range(5)])
    data = bytearray((tmp_path / info.file).read_bytes())
    assert len(_plain_members(data)) == 5 * 5  # the fast path takes our own shards
    samples = _same(data)
    assert [s["__key__"] for s in samples] == [f"v2_s{i:04d}" for i in range(5)]
    assert all(set(s) == {"__key__", "json", "txt", "init.png", "trans.png", "final.png"} for s in samples)
    assert [s["txt"] for s in samples] == [f"caption {i}".encode() for i in range(5)]


def _tar(members: list[tuple[str, bytes]], fmt: int = tarfile.USTAR_FORMAT) -> bytearray:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=fmt) as tf:
        for name, content in members:
            info = tarfile.TarInfo(name)
            info.size = len(content)
            tf.addfile(info, io.BytesIO(content))
    return bytearray(buf.getvalue())


def test_extended_headers_and_upper_case_suffixes_read_as_webdataset_reads_them():
    long_key = "k" * 120  # longer than a ustar name: a pax header
    pax = _tar([(f"{long_key}.json", b"{}"), (f"{long_key}.init.jpg", b"x" * 700), ("b.JSON", b"[]")],
               tarfile.PAX_FORMAT)
    with pytest.raises(_NotPlain):
        _plain_members(pax)
    _same(pax)
    samples = _same(_tar([("a.json", b"{}"), ("a.Init.JPG", b"y"), ("b.json", b"1")]))
    assert [sorted(s) for s in samples] == [["__key__", "init.jpg", "json"], ["__key__", "json"]]


def _outcome(read, data: bytearray):
    try:
        return list(read(data))
    except Exception as e:  # noqa: BLE001 - the failure itself is what is compared
        return type(e)


def test_cut_short_tars_end_as_webdataset_ends_them():
    data = _tar([("a.json", b"{}"), ("a.init.jpg", b"z" * 2000), ("b.json", b"{}")])
    # at a header boundary (the rest is lost, as webdataset reads it), inside a member (an error), before the end blocks
    for cut in (1024, 1536, len(data) - 1024):
        assert _outcome(iter_tar_samples, data[:cut]) == _outcome(_wds_tar_samples, data[:cut])
    duplicate = _tar([("a.json", b"{}"), ("a.json", b"{}")])
    assert _outcome(iter_tar_samples, duplicate) == _outcome(_wds_tar_samples, duplicate) == ValueError


def _entry(info, **changes) -> ShardEntry:
    return ShardEntry.model_validate({**info.to_json(), **changes})


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
def test_read_rows_gives_the_rows_asked_for_in_row_order(tmp_path, fmt):
    samples = [_sample(i) for i in range(5)]
    if fmt == "parquet":
        info = write_parquet_shard(tmp_path, parquet_name("train", 0, 1), "train", samples)
    else:
        info = write_wds_shard(tmp_path, wds_name("train", 0), "train", samples)
    rows = list(read_rows(tmp_path, _entry(info), (1, 3), ["sample_id", "geometry"]))
    assert [r["sample_id"] for r in rows] == ["v2_s0001", "v2_s0003"]
    assert all(r["shard"] == info.file for r in rows)
    assert [r["images"] for r in rows] == [samples[1].images, samples[3].images]
    assert all(r["geometry"]["size"] == [32, 32] for r in rows)
    if fmt == "parquet":  # only the columns asked for (a tar's json member gives its record whole)
        assert all(set(r) == {"sample_id", "geometry", "images", "shard"} for r in rows)
    with pytest.raises(CorruptShard, match=rf"^{info.file}: 5 samples, index.json says 6$"):
        list(read_rows(tmp_path, _entry(info, samples=6), (0,), ["sample_id"]))


def test_read_rows_of_a_tar_that_does_not_parse(tmp_path):
    data = bytes(_tar([("a.json", b"{}"), ("a.json", b"{}")]))
    (tmp_path / "wds").mkdir()
    (tmp_path / "wds" / "x.tar").write_bytes(data)
    entry = ShardEntry(file="wds/x.tar", format="wds", split="train", samples=1, bytes=len(data),
                       sha256=hashlib.sha256(data).hexdigest())
    with pytest.raises(CorruptShard) as e:
        list(read_rows(tmp_path, entry, (0,), ["sample_id"]))
    assert str(e.value) == "wds/x.tar: does not parse (ValueError: a.json: duplicate file name in tar file)"
