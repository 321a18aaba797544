"""Shard writers: both formats load with the standard libraries, hold the same records, and are reproducible."""

from __future__ import annotations

import cv2
import datasets
import numpy as np
import webdataset as wds

from mpi_data.records import Box, Frame, Geometry, Source, Text, TripletRecord
from mpi_data.shards.read import read_parquet_shard, read_wds_shard
from mpi_data.shards.writer import Sample, parquet_name, wds_name, write_parquet_shard, write_wds_shard


def make_sample(i: int) -> Sample:
    rng = np.random.default_rng(i)
    images = {}
    for k, slot in enumerate(("init", "trans", "final")):
        img = np.zeros((224, 224, 3), np.uint8)
        img[..., k] = 200  # init red, trans green, final blue: catches channel order and slot mix-ups
        img[:8, :8] = rng.integers(0, 255, (8, 8, 3))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images[slot] = buf.tobytes()
    box = Box(object_type="object_of_change", noun="cup", noun_readable="cup", instance_number=1,
              x0=10 + i, y0=20, x1=100, y1=120, visible=0.9)
    rec = TripletRecord(
        sample_id=f"v2_s{i}", split="train",
        source=Source(dataset="ego4d-fho-v2", annotation_file="v2/annotations/fho_main.json", video_uid="v",
                      clip_uid="c", action_uid=f"s{i}", videos="clips", video_file="v2/clips/c.mp4",
                      clip_offset=30, fps=30.0, width=640, height=480),
        init=Frame(video_frame=100 + i, clip_frame=70 + i, boxes=[]),
        trans=Frame(video_frame=110 + i, clip_frame=80 + i, boxes=[box]),
        final=Frame(video_frame=120 + i, clip_frame=90 + i, boxes=[box]),
        text=Text(narration="#C C picks a cup", caption="picks a cup", caption_source="human"),
        geometry=Geometry(crop=(80, 0, 560, 480), size=(224, 224)),
    )
    return Sample(rec, images)


def test_parquet_loads_with_datasets_and_decodes_images(tmp_path):
    samples = [make_sample(i) for i in range(5)]
    info = write_parquet_shard(tmp_path, parquet_name("train", 0, 1), "train", samples)
    assert info.samples == 5 and (tmp_path / info.file).stat().st_size == info.bytes
    ds = datasets.load_dataset("parquet", data_dir=str(tmp_path / "parquet"), split="train")
    assert len(ds) == 5
    row = ds[2]
    img = np.asarray(row["trans_image"])  # decoded to a PIL image by the Image feature, no arguments needed
    assert img.shape == (224, 224, 3) and img[100, 100, 1] > 150 and img[100, 100, 0] < 60
    assert row["trans"]["boxes"][0]["x0"] == 12 and row["sample_id"] == "v2_s2"
    assert [r.sample_id for r, _ in read_parquet_shard(tmp_path / info.file)] == [f"v2_s{i}" for i in range(5)]


def test_wds_reads_with_webdataset_in_rgb(tmp_path):
    samples = [make_sample(i) for i in range(4)]
    info = write_wds_shard(tmp_path, wds_name("train", 0), "train", samples)
    got = list(wds.WebDataset(str(tmp_path / info.file), shardshuffle=False).decode("rgb"))
    assert [g["__key__"] for g in got] == [f"v2_s{i}" for i in range(4)]
    for g, s in zip(got, samples):
        assert g["init.jpg"].shape == (224, 224, 3) and g["init.jpg"][100, 100, 0] > 0.6  # red init, in RGB
        assert g["final.jpg"][100, 100, 2] > 0.6
        assert TripletRecord.model_validate(g["json"]) == s.record
        assert g["txt"] == s.record.text.caption == "picks a cup"  # the caption member, as webdataset decodes it


def test_a_sample_without_caption_has_an_empty_txt_member(tmp_path):
    s = make_sample(0)
    rec = s.record.model_copy(update={"text": s.record.text.model_copy(update={"caption": None})})
    info = write_wds_shard(tmp_path, wds_name("train", 0), "train", [Sample(rec, s.images)])
    (got,) = wds.WebDataset(str(tmp_path / info.file), shardshuffle=False)
    assert got["txt"] == b"" and TripletRecord.model_validate_json(got["json"]).text.caption is None


def test_both_formats_hold_the_same_records_and_bytes(tmp_path):
    samples = [make_sample(i) for i in range(3)]
    p = write_parquet_shard(tmp_path, parquet_name("train", 0, 1), "train", samples)
    w = write_wds_shard(tmp_path, wds_name("train", 0), "train", samples)
    assert read_parquet_shard(tmp_path / p.file) == read_wds_shard(tmp_path / w.file)


def test_shards_are_byte_reproducible(tmp_path):
    samples = [make_sample(i) for i in range(3)]
    a = [write_parquet_shard(tmp_path / "a", parquet_name("train", 0, 1), "train", samples),
         write_wds_shard(tmp_path / "a", wds_name("train", 0), "train", samples)]
    b = [write_parquet_shard(tmp_path / "b", parquet_name("train", 0, 1), "train", samples),
         write_wds_shard(tmp_path / "b", wds_name("train", 0), "train", samples)]
    assert [x.sha256 for x in a] == [x.sha256 for x in b]
    assert not list(tmp_path.rglob(".*tmp*"))  # no temporary file left behind


def test_a_tar_is_byte_for_byte_what_webdataset_writes(tmp_path):
    """Tars are written with the standard library; their bytes are those of webdataset's own `TarWriter` given the
    same members, mtime and owner."""
    from mpi_data.shards.writer import TAR_MTIME, TAR_OWNER, caption_text, record_json

    samples = [make_sample(i) for i in range(3)]
    info = write_wds_shard(tmp_path, wds_name("train", 0), "train", samples)
    theirs = tmp_path / "theirs.tar"
    with open(theirs, "wb") as f:
        writer = wds.TarWriter(f, encoder=False, mtime=TAR_MTIME, user=TAR_OWNER, group=TAR_OWNER)
        for s in samples:
            writer.write({"__key__": s.record.sample_id, "json": record_json(s.record), "txt": caption_text(s.record),
                          **{f"{slot}.jpg": s.images[slot] for slot in ("init", "trans", "final")}})
        writer.close()
    assert (tmp_path / info.file).read_bytes() == theirs.read_bytes()
