"""The loader's own tar reader gives the samples webdataset's reader gives, and hands what it does not handle
(extended headers, long names, damaged archives) to webdataset."""

from __future__ import annotations

import io
import tarfile

from mpi_data.loader.dataset import _tar_samples
from mpi_data.shards.read import iter_tar_samples
from mpi_data.shards.writer import wds_name, write_wds_shard
from tests.loader.test_dataset import _sample


def _same(data: bytearray) -> list[dict]:
    ours = list(_tar_samples(data))
    assert ours == list(iter_tar_samples(data))
    return ours


def test_our_shards_read_as_webdataset_reads_them(tmp_path):
    info = write_wds_shard(tmp_path, wds_name("train", 0), "train", [_sample(i) for i in range(5)])
    samples = _same(bytearray((tmp_path / info.file).read_bytes()))
    assert [s["__key__"] for s in samples] == [f"v2_s{i:04d}" for i in range(5)]
    assert all(set(s) == {"__key__", "json", "init.png", "trans.png", "final.png"} for s in samples)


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
    _same(_tar([(f"{long_key}.json", b"{}"), (f"{long_key}.init.jpg", b"x" * 700), ("b.JSON", b"[]")],
               tarfile.PAX_FORMAT))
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
        assert _outcome(_tar_samples, data[:cut]) == _outcome(iter_tar_samples, data[:cut])
    duplicate = _tar([("a.json", b"{}"), ("a.json", b"{}")])
    assert _outcome(_tar_samples, duplicate) == _outcome(iter_tar_samples, duplicate) == ValueError
