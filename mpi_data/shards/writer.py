"""Shard files: Parquet (HF `datasets`-loadable, images as `Image` structs) and WebDataset tars.

Both carry the same records in the same order. A shard appears under its final name only when complete, and the same
samples always give the same bytes (fixed tar mtime/owner/order, no timestamps in Parquet).

Parquet columns: every `TripletRecord` field as a nested column, plus `init_image`, `trans_image`, `final_image`
({bytes, path}). WebDataset members: `KEY.init.jpg`, `KEY.trans.jpg`, `KEY.final.jpg`, `KEY.json` (the record).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import webdataset as wds

from mpi_data.io import commit, temp_path
from mpi_data.records import FRAME_SLOTS, TripletRecord
from mpi_data.shards.tables import arrow_schema

ROWS_PER_GROUP = 100  # bounded row groups: ~100 samples of three 224 JPEGs is a few MB
TAR_MTIME = 0  # an int: a float mtime makes tarfile add a PAX header to every member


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


def image_column(slot: str) -> str:
    return f"{slot}_image"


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
    with open(tmp, "wb") as f:
        # encoder=False: we hand over bytes; fixed mtime and owner make the tar reproducible
        writer = wds.TarWriter(f, encoder=False, mtime=TAR_MTIME, user="mpi-data", group="mpi-data")
        for s in samples:
            obj = {"__key__": s.record.sample_id, "json": record_json(s.record)}
            for slot in FRAME_SLOTS:
                obj[f"{slot}.{s.ext}"] = s.images[slot]
            writer.write(obj)
        writer.close()
    return _finish(tmp, path, rel, "wds", split, len(samples))


def record_json(record: TripletRecord) -> bytes:
    return json.dumps(record.model_dump(mode="json"), sort_keys=True, separators=(",", ":")).encode()


def _finish(tmp: Path, path: Path, rel: str, fmt: str, split: str, n: int) -> ShardInfo:
    h = hashlib.sha256()
    size = 0
    with open(tmp, "rb") as f:
        while b := f.read(1 << 20):
            h.update(b)
            size += len(b)
    commit(tmp, path)
    return ShardInfo(rel, fmt, split, n, size, h.hexdigest())


def read_parquet_shard(source: Path | bytes | bytearray) -> list[tuple[TripletRecord, dict[str, bytes]]]:
    """Records and image bytes of one Parquet shard, from its path or its bytes (see `shards.index.read_shard`)."""
    out = []
    in_memory = isinstance(source, (bytes, bytearray))
    for row in pq.read_table(pa.BufferReader(source) if in_memory else source).to_pylist():
        images = {slot: row.pop(image_column(slot))["bytes"] for slot in FRAME_SLOTS}
        out.append((TripletRecord.model_validate(row), images))
    return out


def read_wds_shard(source: Path | bytes | bytearray) -> list[tuple[TripletRecord, dict[str, bytes]]]:
    """Records and image bytes of one tar, from its path or its bytes, read with webdataset's own tar iterator."""
    from mpi_data.shards.index import iter_tar_samples

    out = []
    in_memory = isinstance(source, (bytes, bytearray))
    path = "tar" if in_memory else source
    for sample in iter_tar_samples(source) if in_memory else iter_wds(source):
        record = TripletRecord.model_validate_json(sample["json"])
        images = {slot: next(v for k, v in sample.items() if k.startswith(f"{slot}.")) for slot in FRAME_SLOTS}
        if record.sample_id != sample["__key__"]:
            raise ValueError(f"{path}: key {sample['__key__']} holds record {record.sample_id}")
        out.append((record, images))
    return out


def iter_wds(path: Path):
    """Raw samples ({__key__, member: bytes}) of one tar, in order, through webdataset's own pipeline.

    No node or worker splitting: the caller decides who reads which shard (see `mpi_data.loader.plan`).
    """
    ds = wds.WebDataset(str(path), shardshuffle=False, empty_check=False, nodesplitter=None, workersplitter=None)
    return iter(ds)
