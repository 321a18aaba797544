"""Small shard folders for the trainer tests, written with our shard writer.

`make_build` draws a learnable toy task: the init frame shows a coloured square on a grey background; in trans and
final the square has moved by a small offset, and the object_of_change box is the moved square. So the interaction
box is predictable from the init frame, which is what the where-to-interact probe measures.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import cv2
import numpy as np

from mpi_data.records import Box, Frame, Geometry, Source, Text, TripletRecord
from mpi_data.shards.tables import write_records
from mpi_data.shards.writer import Sample, parquet_name, write_parquet_shard
from tests.shards.helpers import index_of

COLOURS = {"red": (220, 40, 40), "green": (40, 200, 60), "blue": (40, 70, 220), "yellow": (230, 210, 40)}


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()


def toy_sample(i: int, split: str, size: int, rng: random.Random) -> Sample:
    side = rng.randint(size // 5, size // 2)
    x, y = rng.randint(0, size - side), rng.randint(0, size - side)
    name, colour = rng.choice(sorted(COLOURS.items()))
    images, frames = {}, {}
    for k, slot in enumerate(("init", "trans", "final")):
        dx = min(max(x + k * rng.randint(-2, 2), 0), size - side)
        dy = min(max(y + k * rng.randint(-2, 2), 0), size - side)
        img = np.full((size, size, 3), 90 + 30 * k, np.uint8)
        img[dy:dy + side, dx:dx + side] = colour
        images[slot] = _png(img)
        boxes = [Box(object_type="object_of_change", x0=dx, y0=dy, x1=dx + side, y1=dy + side)]
        frames[slot] = Frame(video_frame=i * 10 + k, clip_frame=i * 10 + k, boxes=boxes)
    caption = f"moves the {name} block"
    record = TripletRecord(
        sample_id=f"toy_{split}_{i:04d}", split=split,
        source=Source(dataset="ego4d-fho-v2", annotation_file="a.json", video_uid=f"v{i % 5}", clip_uid="c",
                      action_uid=f"{split}{i}", videos="clips", video_file="v2/clips/c.mp4", clip_offset=0,
                      fps=30.0, width=size, height=size),
        **frames,
        text=Text(caption=caption, caption_source="human", human_caption=caption,
                  auto_caption=f"a {name} square slides", auto_caption_source="auto:toy@0"),
        geometry=Geometry(crop=(0, 0, size, size), size=(size, size)),
    )
    return Sample(record, images, "png")


def make_build(out: Path, n_train: int = 48, n_val: int = 16, size: int = 32, shard_samples: int = 16,
               seed: int = 0, variant: str | None = None) -> Path:
    """A build folder (Parquet shards, manifest, index.json) of the toy task; `variant` sets recipe.frames.variant."""
    out = Path(out)
    rng = random.Random(seed)
    shards, records = [], []
    for split, n in (("train", n_train), ("val", n_val)):
        samples = [toy_sample(i, split, size, rng) for i in range(n)]
        chunks = [samples[k:k + shard_samples] for k in range(0, n, shard_samples)]
        for k, chunk in enumerate(chunks):
            shards.append(write_parquet_shard(out, parquet_name(split, k, len(chunks)), split, chunk))
        records += [s.record for s in samples]
    write_records(out / "manifest.parquet", TripletRecord, records)
    frames = {"image_size": size, "crop": "center"} | ({"variant": variant} if variant else {})
    index = {"recipe": {"frames": frames}, **index_of(shards)}
    (out / "index.json").write_text(json.dumps(index))
    return out


class Stop(Exception):
    """Raised by `stop_at`: a run cut short after a step, as a kill would leave it."""


def stop_at(n: int):
    """An `on_step` that stops the run once step `n` is done."""
    def on_step(step, total, metrics):
        if step == n:
            raise Stop

    return on_step
