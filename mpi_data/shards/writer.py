"""Writing shard files (`mpi_data.shards.read` reads them): Parquet (HF `datasets`-loadable, images as `Image` structs) and WebDataset tars.

Both carry the same records in the same order. A shard appears under its final name only when complete, and the same
samples always give the same bytes (fixed tar mtime/owner/order, no timestamps in Parquet).

Parquet columns: every `TripletRecord` field as a nested column, plus `init_image`, `trans_image`, `final_image`
({bytes, path}). WebDataset members: `KEY.init.jpg`, `KEY.trans.jpg`, `KEY.final.jpg`, `KEY.json` (the record) and
`KEY.txt` (the record's active caption, `text.caption`, as UTF-8; empty when it has none), the caption member that
WebDataset tools look for.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from mpi_data.io import commit, temp_path
from mpi_data.records import FRAME_SLOTS, TripletRecord
from mpi_data.shards.tables import arrow_schema, image_column

ROWS_PER_GROUP = 100  # bounded row groups: ~100 samples of three 224 JPEGs is a few MB
TAR_MTIME = 0  # an int: a float mtime makes tarfile add a PAX header to every member
TAR_OWNER = "mpi-data"  # user and group name of every member
BUILD_LAYOUT = 2
"""What files a build holds and what is in them, part of every build's key; raised when that changes (2: a `.txt`
caption member per tar sample and a wids shard list per split), so an OUT written before is not taken as up to
date by a rerun of ingest or autolabel."""


@dataclass(frozen=True)
class Sample:
    record: TripletRecord
    images: dict[str, bytes]  # slot -> encoded image
    ext: str = "jpg"


@dataclass(frozen=True)
class ShardInfo:
    file: str  # relative to OUT
    format: str
    split: str
    samples: int
    bytes: int
    sha256: str

    def to_json(self) -> dict:
        return dict(self.__dict__)



def parquet_schema() -> pa.Schema:
    """The shard schema with the `datasets` features metadata, so `load_dataset("parquet")` decodes images."""
    import datasets  # heavy; readers of shards never need it

    features = datasets.Features.from_arrow_schema(arrow_schema(TripletRecord))
    for slot in FRAME_SLOTS:
        features[image_column(slot)] = datasets.Image()
    return features.arrow_schema


def parquet_name(split: str, i: int, n: int) -> str:
    return f"parquet/{split}-{i:05d}-of-{n:05d}.parquet"


def wds_name(split: str, i: int) -> str:
    return f"wds/{split}-{i:06d}.tar"


def write_parquet_shard(out: Path, rel: str, split: str, samples: Sequence[Sample]) -> ShardInfo:
    schema = parquet_schema()
    rows = []
    for s in samples:
        row = s.record.model_dump(mode="json")
        for slot in FRAME_SLOTS:
            row[image_column(slot)] = {"bytes": s.images[slot], "path": f"{s.record.sample_id}.{slot}.{s.ext}"}
        rows.append(row)
    table = pa.Table.from_pylist(rows, schema=schema)
    path = Path(out) / rel
    tmp = temp_path(path)
    pq.write_table(table, tmp, row_group_size=ROWS_PER_GROUP, compression="zstd", write_statistics=False)
    return _finish(tmp, path, rel, "parquet", split, len(samples))


def write_wds_shard(out: Path, rel: str, split: str, samples: Sequence[Sample]) -> ShardInfo:
    path = Path(out) / rel
    tmp = temp_path(path)
    with open(tmp, "wb") as f, tarfile.open(fileobj=f, mode="w|") as tar:
        for s in samples:
            members = {"json": record_json(s.record), "txt": caption_text(s.record),
                       **{f"{slot}.{s.ext}": s.images[slot] for slot in FRAME_SLOTS}}
            for name in sorted(members):
                _add_member(tar, f"{s.record.sample_id}.{name}", members[name])
    return _finish(tmp, path, rel, "wds", split, len(samples))


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    """One tar member as webdataset's `TarWriter` writes it (members of a sample in sorted order, mode 0444, the
    fixed mtime and owner), so the tar is byte for byte what `TarWriter(f, encoder=False, mtime=TAR_MTIME,
    user=TAR_OWNER, group=TAR_OWNER)` makes. Written with the standard library rather than through webdataset:
    importing webdataset imports torch whenever torch is installed, seconds of CPU and hundreds of MB for every
    ingest, which never needs it."""
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), TAR_MTIME, 0o444
    info.uname = info.gname = TAR_OWNER
    tar.addfile(info, io.BytesIO(data))


def record_json(record: TripletRecord) -> bytes:
    return json.dumps(record.model_dump(mode="json"), sort_keys=True, separators=(",", ":")).encode()


def caption_text(record: TripletRecord) -> bytes:
    """A sample's `.txt` member: the active caption (the one the loader trains on), empty when there is none."""
    return (record.text.caption or "").encode()


def _finish(tmp: Path, path: Path, rel: str, fmt: str, split: str, n: int) -> ShardInfo:
    h = hashlib.sha256()
    size = 0
    with open(tmp, "rb") as f:
        while b := f.read(1 << 20):
            h.update(b)
            size += len(b)
    commit(tmp, path)
    return ShardInfo(rel, fmt, split, n, size, h.hexdigest())
