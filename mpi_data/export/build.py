"""A finished build as the exports read it: one shard at a time, in index order, each shard verified as it is read.

Both shard formats hold the same records and bytes; the exports read the Parquet shards where the build has them,
else the tars. Boxes are handed on as stored: `x0, y0, x1, y1` in pixels of the stored image. FiftyOne wants them
relative (`[x, y, w, h]` in [0, 1] of the image), COCO as `[x, y, w, h]` in pixels; `relative_box` and
`pixel_box` convert one way and back.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mpi_data.records import Box, TripletRecord
from mpi_data.shards.index import BuildIndex, ShardEntry, read_index_bytes
from mpi_data.shards.read import read_samples


@dataclass(frozen=True)
class Build:
    """A build's checked index, the exact bytes it was parsed from, and the shards the exports read."""

    out: Path | str
    index: BuildIndex
    index_sha256: str
    shards: list[ShardEntry]

    @property
    def samples(self) -> int:
        return sum(s.samples for s in self.shards)

    @property
    def lineage(self) -> dict | None:
        """The `lineage` entry of an autolabel build (its parent, settings, prompt), None for an ingest build."""
        return getattr(self.index, "lineage", None)

    def splits(self) -> list[str]:
        return sorted({s.split for s in self.shards})

    def read(self) -> Iterator[tuple[ShardEntry, list[tuple[TripletRecord, dict[str, bytes]]]]]:
        """Each shard with its (record, images) samples, every image checked to decode at its record's size; one
        shard in memory at a time."""
        for entry in self.shards:
            yield entry, read_samples(self.out, entry)


def open_build(out: Path | str) -> Build:
    """OUT's index (`BadIndex` when it is missing or malformed) and the shards of one format."""
    index, data = read_index_bytes(out)
    fmt = "parquet" if any(s.format == "parquet" for s in index.shards) else "wds"
    return Build(out, index, hashlib.sha256(data).hexdigest(), [s for s in index.shards if s.format == fmt])


def image_suffix(data: bytes) -> str:
    """The file suffix of a stored image from its first bytes: `.png` or `.jpg` (the two formats a build stores)."""
    return ".png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ".jpg"


def relative_box(box: Box, width: int, height: int) -> list[float]:
    """FiftyOne's `bounding_box` of a stored box: `[x, y, w, h]` as fractions of the image's width and height."""
    return [box.x0 / width, box.y0 / height, (box.x1 - box.x0) / width, (box.y1 - box.y0) / height]


def pixel_box(bounding_box: list[float], width: int, height: int) -> tuple[float, float, float, float]:
    """`x0, y0, x1, y1` in pixels of a relative `[x, y, w, h]`: the inverse of `relative_box` (to rounding)."""
    x, y, w, h = bounding_box
    return x * width, y * height, (x + w) * width, (y + h) * height


def coco_box(box: Box) -> list[float]:
    """COCO's `bbox` of a stored box: `[x, y, width, height]` in pixels of the stored image."""
    return [box.x0, box.y0, box.x1 - box.x0, box.y1 - box.y0]
