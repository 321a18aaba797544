"""Reading shards, one way for every reader (validate, inspect, the loader, autolabel, tests).

`read_shard(OUT, entry)` reads a shard once, hashing while it reads, and returns its bytes only when their size and
sha256 are the ones the index records; `CorruptShard` otherwise. Parsing then works on those bytes (no second pass):
`read_parquet_shard` and `read_wds_shard` give (record, image bytes) per sample, `iter_tar_samples` the raw members
of a tar held in memory, grouped by webdataset's own rules, and `read_samples` all of that with every image decoded
once and checked against its record. OUT may be a URL (`mpi_data.storage`): the size of a shard is taken from the
object before a byte is read, and every read error names the URL.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import webdataset as wds

from mpi_data.records import FRAME_SLOTS, TripletRecord
from mpi_data.shards.index import CorruptShard, ShardEntry, shard_path
from mpi_data.shards.tables import image_column
from mpi_data.storage import describe

READ_CHUNK = 1 << 20
REMOTE_CHUNK = 16 << 20  # one ranged GET per chunk from an object store: few requests, bounded extra memory


def read_shard(out: Path | str, entry: ShardEntry) -> bytearray:
    """The shard's bytes, read once into one buffer and hashed while read; `CorruptShard` when its size or sha256
    differ from the index (the size is checked first, so a forged size never sizes a buffer)."""
    path = shard_path(out, entry)
    h = hashlib.sha256()
    try:
        if isinstance(path, Path):
            with open(path, "rb") as f:
                buf = _sized_buffer(entry, os.fstat(f.fileno()).st_size)
                done = _read_hashed(f, buf, h, READ_CHUNK)
        else:  # an object: its size from the store, then ranged reads (one GET per chunk)
            buf = _sized_buffer(entry, path.fs.size(path.path))
            with path.fs.open(path.path, "rb", block_size=REMOTE_CHUNK, cache_type="none", size=len(buf)) as f:
                done = _read_hashed(f, buf, h, REMOTE_CHUNK)
    except CorruptShard:
        raise
    except OSError as e:
        if isinstance(path, Path):
            raise CorruptShard(f"{entry.file}: cannot be read ({e.strerror or e})") from None
        what = "not found" if isinstance(e, FileNotFoundError) else f"cannot be read ({describe(e)})"
        raise CorruptShard(f"{path}: {what}") from None
    except Exception as e:  # noqa: BLE001 - an object store's client raises its own errors (credentials, network)
        raise CorruptShard(f"{path}: cannot be read ({describe(e)})") from None
    if done != len(buf):
        raise CorruptShard(f"{entry.file}: ended after {done} of {len(buf)} bytes (changed while read)")
    if h.hexdigest() != entry.sha256:
        raise CorruptShard(f"{entry.file}: sha256 differs from index.json (the file changed after the build)")
    return buf


def _sized_buffer(entry: ShardEntry, size: int) -> bytearray:
    if size != entry.bytes:
        raise CorruptShard(f"{entry.file}: {size} bytes, index.json says {entry.bytes}")
    return bytearray(size)


def _read_hashed(f, buf: bytearray, h, chunk: int) -> int:
    """Fill `buf` from `f` with `readinto`, hashing each chunk as it lands; returns the bytes read."""
    done, size = 0, len(buf)
    with memoryview(buf) as view:
        while done < size and (n := f.readinto(view[done:done + chunk])):
            h.update(view[done:done + n])
            done += n
    return done


def iter_tar_samples(data: bytes | bytearray) -> Iterator[dict]:
    """Raw samples ({__key__, member: bytes}) of a tar held in memory, grouped by webdataset's own rules."""
    from webdataset.tariterators import group_by_keys, tar_file_iterator

    members = ({**m, "__url__": "memory"} for m in tar_file_iterator(io.BytesIO(data)))
    for sample in group_by_keys(members):
        sample.pop("__url__", None)
        yield sample


def checked_image(img, size: tuple[int, int], where: str):
    """A decoded image (None: it did not decode) that must be `size` (w, h); `CorruptShard` naming `where` if not."""
    if img is None:
        raise CorruptShard(f"{where}: image does not decode")
    w, h = size
    if img.shape[:2] != (h, w):
        raise CorruptShard(f"{where}: image is {img.shape[1]}x{img.shape[0]}, the record says {w}x{h}")
    return img


def read_samples(out: Path, entry: ShardEntry) -> list:
    """(record, images) of every sample of a verified shard, every image decoded once at the size its record gives;
    `CorruptShard` when the shard cannot be trusted or parsed, or an image is bad."""
    import cv2
    import numpy as np

    data = read_shard(out, entry)
    try:
        samples = (read_parquet_shard if entry.format == "parquet" else read_wds_shard)(data)
    except Exception as e:  # noqa: BLE001 - whatever the parser says, it is about this shard
        raise CorruptShard(f"{entry.file}: does not parse ({error_line(e)})") from None
    if len(samples) != entry.samples:
        raise CorruptShard(f"{entry.file}: {len(samples)} samples, index.json says {entry.samples}")
    for record, images in samples:
        for slot in FRAME_SLOTS:
            img = cv2.imdecode(np.frombuffer(images[slot] or b"\0", np.uint8), cv2.IMREAD_UNCHANGED)
            checked_image(img, record.geometry.size, f"{entry.file}: sample {record.sample_id} {slot}")
    return samples


def read_parquet_shard(source: Path | bytes | bytearray) -> list[tuple[TripletRecord, dict[str, bytes]]]:
    """Records and image bytes of one Parquet shard, from its path or its bytes (see `read_shard`)."""
    out = []
    in_memory = isinstance(source, (bytes, bytearray))
    for row in pq.read_table(pa.BufferReader(source) if in_memory else source).to_pylist():
        images = {slot: row.pop(image_column(slot))["bytes"] for slot in FRAME_SLOTS}
        out.append((TripletRecord.model_validate(row), images))
    return out


def read_wds_shard(source: Path | bytes | bytearray) -> list[tuple[TripletRecord, dict[str, bytes]]]:
    """Records and image bytes of one tar, from its path or its bytes, read with webdataset's own tar iterator."""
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


def error_line(e: BaseException) -> str:
    """`Type: first line of the message` (at most 200 characters of it) of a library's exception."""
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200]}" if text else type(e).__name__
