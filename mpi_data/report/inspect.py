"""`mpi-data inspect`: a contact sheet from a built folder's shards (read through the index, each one verified)."""

from __future__ import annotations

from pathlib import Path

from mpi_data.errors import UserError
from mpi_data.io import write_bytes_atomic
from mpi_data.report.sheet import contact_sheet, encode_png
from mpi_data.shards.index import read_index
from mpi_data.shards.read import read_samples


def inspect(out: Path | str, target: Path, n: int = 16, split: str | None = None) -> int:
    """Write a PNG contact sheet of the first `n` samples (of `split`) and return how many it shows.

    `BadIndex` for a malformed index, `CorruptShard` for a shard that differs from it (both ValueErrors).
    """
    shards = read_index(out).shards
    fmt = "parquet" if any(s.format == "parquet" for s in shards) else "wds"
    samples = []
    for s in shards:
        if s.format != fmt or (split and s.split != split):
            continue
        samples += read_samples(out, s)[: n - len(samples)]
        if len(samples) >= n:
            break
    if not samples:
        raise UserError(f"{out} has no samples{f' in split {split}' if split else ''}")
    write_bytes_atomic(Path(target), encode_png(contact_sheet(samples)))
    return len(samples)
