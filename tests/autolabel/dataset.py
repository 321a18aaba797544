"""A small built dataset, written with the project's own writers, that `validate` accepts.

14 samples: train in shards of 4, 4 and 2, val in one shard of 4, both formats; 2 rejects. Captions: every fourth
sample (i % 4 == 3) has none (the fill-missing targets). Boxes: no init boxes; trans and final carry a human
object_of_change box, except sample 5 whose final box is mostly cropped (visible 0.3). Sample 13 names no noun.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mpi_data.records import Box, Frame, Geometry, Reject, Source, Text, TripletRecord
from mpi_data.shards.tables import write_records
from mpi_data.shards.writer import Sample, parquet_name, wds_name, write_parquet_shard, write_wds_shard

SIZE = 64
LAYOUT = {"train": [4, 4, 2], "val": [4]}
N = sum(sum(v) for v in LAYOUT.values())
NO_CAPTION = {i for i in range(N) if i % 4 == 3}
NO_NOUN = 13
LOW_VISIBLE = 5


def make_sample(i: int, split: str) -> Sample:
    rng = np.random.default_rng(i)
    images = {}
    for k, slot in enumerate(("init", "trans", "final")):
        img = np.full((SIZE, SIZE, 3), 40, np.uint8)
        img[..., k] = 200
        img[:16, :16] = rng.integers(0, 255, (16, 16, 3))
        images[slot] = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    noun = None if i == NO_NOUN else "cup"

    def box(visible=0.9):
        return Box(object_type="object_of_change", noun=noun, noun_readable=noun, x0=10, y0=12, x1=40, y1=44,
                   visible=visible)

    caption = None if i in NO_CAPTION else f"picks cup {i}"
    text = Text(narration=None if caption is None else f"#C C picks cup {i}", caption=caption,
                caption_source="human" if caption else None, human_caption=caption, actor="camera_wearer",
                verb="take_(pick,_grab,_get)", verb_readable="take", noun=noun, noun_readable=noun)
    rec = TripletRecord(
        sample_id=f"v2_s{i:03d}", split=split,
        source=Source(dataset="ego4d-fho-v2", annotation_file="v2/annotations/fho_main.json", video_uid=f"v{i % 3}",
                      clip_uid=f"c{i % 3}", action_uid=f"s{i}", videos="clips", video_file=f"v2/clips/c{i % 3}.mp4",
                      clip_offset=30, fps=30.0, width=640, height=480),
        init=Frame(video_frame=100 + i, clip_frame=70 + i, boxes=[]),
        trans=Frame(video_frame=110 + i, clip_frame=80 + i, boxes=[box()]),
        final=Frame(video_frame=120 + i, clip_frame=90 + i, boxes=[box(0.3 if i == LOW_VISIBLE else 0.9)]),
        text=text,
        geometry=Geometry(crop=(80, 0, 560, 480), size=(SIZE, SIZE)),
    )
    return Sample(rec, images)


def build_source(out: Path) -> Path:
    out = Path(out)
    shards, records, i = [], [], 0
    by_split = {}
    for split, sizes in LAYOUT.items():
        for k, n in enumerate(sizes):
            samples = [make_sample(i + j, split) for j in range(n)]
            i += n
            records += [s.record for s in samples]
            shards.append(write_parquet_shard(out, parquet_name(split, k, len(sizes)), split, samples))
            shards.append(write_wds_shard(out, wds_name(split, k), split, samples))
        by_split[split] = sum(sizes)
    rejects = [Reject(reason="no_target_box", detail="pnr frame has no object_of_change box", dataset="ego4d-fho-v2",
                      annotation_file="v2/annotations/fho_main.json", json_path=f"videos[0].annotated_intervals[{k}]")
               for k in range(2)]
    write_records(out / "manifest.parquet", TripletRecord, records)
    write_records(out / "rejects.parquet", Reject, rejects)
    index = {
        "schema_version": "1",
        "created_by": "mpi-data test",
        "build_key": {"recipe": {"test": True}},
        "recipe": {"test": True},
        "sources": [],
        "totals": {"actions_read": N + 2, "accepted": N, "rejected": 2, "rejected_by_reason": {"no_target_box": 2},
                   "annotations_accepted": N, "annotation_rejected_by_reason": {"no_target_box": 2}, "warnings": {},
                   "by_split": by_split},
        "files": {"manifest": "manifest.parquet", "rejects": "rejects.parquet"},
        "shards": [s.to_json() for s in shards],
    }
    (out / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    (out / "README.md").write_text("# test build\n")
    return out
