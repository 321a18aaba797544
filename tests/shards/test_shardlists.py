"""The wids shard lists of a build: `wids.ShardListDataset` reads each split's samples, the same as the Parquet rows,
from a copy of the build in another folder (the lists' urls are relative to the lists)."""

from __future__ import annotations

import functools
import json
import shutil

import PIL.Image
import pyarrow.parquet as pq
import pytest
import wids
from wids.wids_decode import default_decoder

from mpi_data.records import FRAME_SLOTS
from mpi_data.shards.shardlists import SHARD_LISTS, shard_list_name, shard_lists


@pytest.fixture(scope="module")
def moved(builds, tmp_path_factory):
    out = tmp_path_factory.mktemp("moved") / "elsewhere"
    shutil.copytree(builds("clips"), out)
    return out


def _parquet_rows(out, split: str) -> list[dict]:
    index = json.loads((out / "index.json").read_text())
    files = [s["file"] for s in index["shards"] if s["format"] == "parquet" and s["split"] == split]
    return [row for f in files for row in pq.read_table(out / f).to_pylist()]


def _raw(sample: dict) -> dict:
    """A wids sample with each member's stream read to bytes."""
    return {k: v.read() if hasattr(v, "read") else v for k, v in sample.items()}


@pytest.mark.parametrize("split", ["train", "val"])
def test_wids_reads_each_split_as_the_parquet_rows(moved, split, tmp_path):
    rows = _parquet_rows(moved, split)
    ds = wids.ShardListDataset(str(moved / shard_list_name(split)), cache_dir=str(tmp_path / "wids"),
                               transformations=_raw)
    assert len(ds) == len(rows) > 0
    for i in (0, len(rows) - 1, len(rows) // 2):  # random access: first, last, one between
        sample, row = ds[i], rows[i]
        assert sample["__key__"] == row["sample_id"]
        assert sample[".txt"].decode() == row["text"]["caption"]
        assert json.loads(sample[".json"]) == {k: v for k, v in row.items() if not k.endswith("_image")}
        for slot in FRAME_SLOTS:
            assert sample[f".{slot}.jpg"] == row[f"{slot}_image"]["bytes"]


def test_wids_decodes_the_caption_and_images_the_way_the_card_shows(moved):
    """`localname=str` reads the tars in place; wids' own decoder gives the caption as str and PIL images."""
    rows = _parquet_rows(moved, "val")
    decode = functools.partial(default_decoder, format="PIL")
    ds = wids.ShardListDataset(str(moved / shard_list_name("val")), localname=str, transformations=decode)
    sample = ds[len(ds) - 1]
    assert sample[".txt"] == rows[-1]["text"]["caption"] and sample[".json"]["sample_id"] == rows[-1]["sample_id"]
    assert isinstance(sample[".init.jpg"], PIL.Image.Image) and sample[".init.jpg"].size == (224, 224)
    assert sorted(p.name for p in (moved / "wds").iterdir()) == ["train-000000.tar", "val-000000.tar"]  # no copy


def test_shard_lists_per_split_in_shard_order():
    shards = [{"file": f"wds/train-{i:06d}.tar", "format": "wds", "split": "train", "samples": 5 - i, "bytes": 10 * i}
              for i in range(3)] + [{"file": "parquet/val-00000-of-00001.parquet", "format": "parquet",
                                     "split": "val", "samples": 2, "bytes": 1}]
    lists = shard_lists(shards)
    assert list(lists) == ["train"]  # a split with no tars has no list
    assert [s["url"] for s in lists["train"]["shardlist"]] == [f"wds/train-{i:06d}.tar" for i in range(3)]
    assert [s["nsamples"] for s in lists["train"]["shardlist"]] == [5, 4, 3]
    assert SHARD_LISTS == ("train.wids.json", "val.wids.json", "test.wids.json")
