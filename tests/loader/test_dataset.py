"""The streaming loader: exactly-once splitting, determinism, resume, target choice, box-safe crops."""

from __future__ import annotations

import json
from collections import Counter

import cv2
import numpy as np
import pytest
import torch

from mpi_data.loader.dataset import (
    LoaderConfig,
    TripletLoader,
    TripletStream,
    batch_order,
    make_sample,
    resume_plan,
)
from mpi_data.records import Box, Frame, Geometry, Source, Text, TripletRecord
from mpi_data.shards.tables import write_records
from mpi_data.shards.writer import Sample, parquet_name, wds_name, write_parquet_shard, write_wds_shard
from tests.shards.helpers import index_of

SLOT_VALUE = {"init": 40, "trans": 120, "final": 200}  # grey level of each slot's background


def _jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()


def _sample(i: int, w: int = 32, h: int = 32, box=(4, 6, 20, 18)) -> Sample:
    images, frames = {}, {}
    for slot, v in SLOT_VALUE.items():
        img = np.full((h, w, 3), v, np.uint8)
        img[0, 0] = (i % 256, i // 256, 7)  # the sample's number in its pixels
        x0, y0, x1, y1 = box
        img[y0:y1, x0:x1] = (255, 0, 0)
        images[slot] = _jpeg(img)
        boxes = [Box(object_type="object_of_change", x0=x0, y0=y0, x1=x1, y1=y1)] if slot != "init" else []
        frames[slot] = Frame(video_frame=i * 10 + SLOT_VALUE[slot] // 40, clip_frame=i, boxes=boxes)
    rec = TripletRecord(
        sample_id=f"v2_s{i:04d}", split="train",
        source=Source(dataset="ego4d-fho-v2", annotation_file="a.json", video_uid=f"v{i % 3}", clip_uid="c",
                      action_uid=f"s{i}", videos="clips", video_file="v2/clips/c.mp4", clip_offset=0, fps=30.0,
                      width=w, height=h),
        **frames,
        text=Text(caption=f"caption {i}", caption_source="human", human_caption=f"caption {i}",
                  auto_caption=f"auto {i}", auto_caption_source="auto:m@x"),
        geometry=Geometry(crop=(0, 0, w, h), size=(w, h)),
    )
    return Sample(rec, images, "png")


def build(tmp_path, sizes, fmt="parquet", **kw):
    out = tmp_path / f"build-{fmt}"
    shards, records, i = [], [], 0
    for k, n in enumerate(sizes):
        samples = [_sample(i + j, **kw) for j in range(n)]
        i += n
        records += [s.record for s in samples]
        if fmt == "parquet":
            shards.append(write_parquet_shard(out, parquet_name("train", k, len(sizes)), "train", samples))
        else:
            shards.append(write_wds_shard(out, wds_name("train", k), "train", samples))
    write_records(out / "manifest.parquet", TripletRecord, records)
    (out / "index.json").write_text(json.dumps(index_of(shards)))
    return out, i


def ids_of(batches) -> list[str]:
    return [sid for b in batches for sid in b["sample_id"]]


def run_epoch(out, cfg, world, workers, epoch=0):
    got = []
    for rank in range(world):
        loader = TripletLoader(TripletStream(out, "train", cfg, rank=rank, world_size=world), num_workers=workers)
        loader.set_epoch(epoch)
        got.append(ids_of(list(loader)))
    return got


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
def test_world_2_workers_2_uneven_shards_every_sample_once(tmp_path, fmt):
    out, n = build(tmp_path, [7, 1, 12, 3, 9], fmt)
    cfg = LoaderConfig(batch_size=4, shuffle_buffer=8)
    per_rank = run_epoch(out, cfg, world=2, workers=2)
    every = [sid for r in per_rank for sid in r]
    assert sorted(every) == sorted(f"v2_s{i:04d}" for i in range(n))
    assert abs(len(per_rank[0]) - len(per_rank[1])) <= 1


def test_fewer_shards_than_consumers_splits_finer_without_hang(tmp_path):
    out, n = build(tmp_path, [5])
    cfg = LoaderConfig(batch_size=2, shuffle_buffer=1)
    per_rank = run_epoch(out, cfg, world=2, workers=2)
    assert Counter(sid for r in per_rank for sid in r) == Counter(f"v2_s{i:04d}" for i in range(n))


def test_more_consumers_than_samples_yields_each_sample_once(tmp_path):
    out, n = build(tmp_path, [2, 1])
    per_rank = run_epoch(out, LoaderConfig(batch_size=1), world=2, workers=3)
    assert sorted(sid for r in per_rank for sid in r) == [f"v2_s{i:04d}" for i in range(n)]


def test_shuffle_is_deterministic_and_changes_with_epoch(tmp_path):
    out, _ = build(tmp_path, [10, 10, 10])
    cfg = LoaderConfig(batch_size=5, shuffle_buffer=16)
    a = run_epoch(out, cfg, 1, 0, epoch=0)
    assert a == run_epoch(out, cfg, 1, 0, epoch=0)
    assert run_epoch(out, cfg, 1, 0, epoch=1) != a
    assert sorted(a[0]) == sorted(run_epoch(out, cfg, 1, 0, epoch=1)[0])


def test_batch_order_and_resume_plan():
    assert batch_order([2, 3, 1]) == [0, 1, 2, 0, 1, 1]
    roles, skip = resume_plan([3, 3], 1)
    assert roles == [1, 0] and skip == {0: 1, 1: 0}
    with pytest.raises(ValueError, match="only 6 batches"):
        resume_plan([3, 3], 7)


@pytest.mark.parametrize("workers", [0, 2, 3])
@pytest.mark.parametrize("stop", [1, 3, 5])
def test_mid_epoch_resume_yields_exactly_the_remaining_batches(tmp_path, workers, stop):
    out, _ = build(tmp_path, [6, 2, 9, 4])
    cfg = LoaderConfig(batch_size=2, shuffle_buffer=4)
    straight = ids_of(TripletLoader(TripletStream(out, "train", cfg), num_workers=workers))
    first = TripletLoader(TripletStream(out, "train", cfg), num_workers=workers)
    seen = []
    for b in first:
        seen.append(b)
        if len(seen) == stop:
            break
    state = first.state_dict()
    resumed = TripletLoader(TripletStream(out, "train", cfg), num_workers=workers)
    resumed.load_state_dict(state)
    assert ids_of(seen) + ids_of(list(resumed)) == straight


def test_target_choice_follows_p_and_the_box_follows_det_target(tmp_path):
    out, _ = build(tmp_path, [40])
    for p, target in ((0.0, "final"), (1.0, "trans")):
        batches = list(TripletLoader(TripletStream(out, "train", LoaderConfig(batch_size=8, p=p))))
        t = torch.cat([b["target"] for b in batches])
        assert (t[:, 0, 16, 28] - SLOT_VALUE[target]).abs().max() <= 3  # the target's grey level, not the other
        seen = torch.cat([b["inputs"][:, 1] for b in batches])
        other = "trans" if target == "final" else "final"
        assert (seen[:, 0, 16, 28] - SLOT_VALUE[other]).abs().max() <= 3
        assert (torch.cat([b["inputs"][:, 0] for b in batches])[:, 0, 16, 28] - SLOT_VALUE["init"]).abs().max() <= 3
    slots = torch.cat([b["target_slot"] for b in TripletLoader(TripletStream(out, "train", LoaderConfig(p=0.5)))])
    assert 8 < int((slots == 1).sum()) < 32


def test_seen_box_ablation_uses_the_seen_frame(tmp_path):
    a = _sample(0)
    raw = a.record.model_dump(mode="json")
    raw["images"], raw["shard"] = a.images, "parquet/train-00000-of-00001.parquet"
    raw["final"]["boxes"][0].update(x0=10, x1=30)  # make the final box differ from the trans box
    unseen = make_sample(raw, LoaderConfig(p=0.0), epoch=0)  # target final
    seen = make_sample(raw, LoaderConfig(p=0.0, det_target="seen"), epoch=0)  # box of trans
    assert list(unseen["box"]) == pytest.approx([20 / 32, 12 / 32, 20 / 32, 12 / 32])
    assert list(seen["box"]) == pytest.approx([12 / 32, 12 / 32, 16 / 32, 12 / 32])


def test_caption_source(tmp_path):
    out, _ = build(tmp_path, [4])
    for source, prefix in (("active", "caption"), ("human", "caption"), ("auto", "auto")):
        b = next(iter(TripletLoader(TripletStream(out, "train", LoaderConfig(caption_source=source)))))
        assert all(c.startswith(prefix) for c in b["caption"])


def test_data_fraction_is_a_deterministic_subset(tmp_path):
    out, n = build(tmp_path, [50, 50])
    half = run_epoch(out, LoaderConfig(batch_size=10, data_fraction=0.5), 1, 0)[0]
    assert 30 < len(half) < 70 and len(set(half)) == len(half)
    assert sorted(half) == sorted(run_epoch(out, LoaderConfig(batch_size=7, data_fraction=0.5), 2, 2)[0]
                                  + run_epoch(out, LoaderConfig(batch_size=7, data_fraction=0.5), 2, 2)[1])


def test_box_safe_random_crop_on_uncropped_frames_keeps_the_box(tmp_path):
    """Wide frames (crop=full builds) get a square crop that keeps the box; checked on the red pixels."""
    out, _ = build(tmp_path, [12], w=64, h=32, box=(44, 6, 60, 18))
    for b in TripletLoader(TripletStream(out, "train", LoaderConfig(batch_size=12, image_size=32))):
        assert b["target"].shape[-2:] == (32, 32)
        for img, box in zip(b["target"], b["box"]):
            red = (img[0] > 200) & (img[1] < 60)
            ys, xs = np.nonzero(red.numpy())
            cx, cy, w, h = (box * 32).tolist()
            assert xs.min() == pytest.approx(cx - w / 2, abs=1) and xs.max() + 1 == pytest.approx(cx + w / 2, abs=1)
            assert ys.min() == pytest.approx(cy - h / 2, abs=1) and w == pytest.approx(16, abs=0.01)


def test_drop_last_leaves_out_other_samples_each_epoch(tmp_path):
    """2 ranks x batches of 16 over 116 samples: 96 seen per epoch; the 20 left out change, so two epochs see all."""
    out, n = build(tmp_path, [40, 40, 36])
    cfg = LoaderConfig(batch_size=16, shuffle_buffer=32, image_size=32, drop_last=True)
    seen = []
    for epoch in range(3):
        numbers = []
        for rank in range(2):
            loader = TripletLoader(TripletStream(out, "train", cfg, rank=rank, world_size=2))
            loader.set_epoch(epoch)
            batches = list(loader)
            assert len(batches) == len(loader) == 3 and all(len(b["sample_id"]) == 16 for b in batches)
            # the sample's number is in the top-left pixel of every decoded image
            numbers += [int(t[0, 0, 0]) + 256 * int(t[1, 0, 0]) for b in batches for t in b["target"]]
        assert len(numbers) == len(set(numbers)) == 96
        seen.append(set(numbers))
    left_out = [set(range(n)) - s for s in seen]
    assert all(len(x) == 20 for x in left_out)
    assert not left_out[0] & left_out[1] and not left_out[1] & left_out[2]
    assert seen[0] | seen[1] == set(range(n))
