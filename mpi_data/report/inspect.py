"""`mpi-data inspect`: a contact sheet from a built folder's shards."""

from __future__ import annotations

import json
from pathlib import Path

from mpi_data.io import write_bytes_atomic
from mpi_data.report.sheet import contact_sheet, encode_png
from mpi_data.shards.writer import read_parquet_shard, read_wds_shard


def inspect(out: Path, target: Path, n: int = 16, split: str | None = None) -> int:
    """Write a PNG contact sheet of the first `n` samples (of `split`) and return how many it shows."""
    index_path = Path(out) / "index.json"
    if not index_path.exists():
        raise FileNotFoundError(f"{index_path} not found: is {out} a finished build?")
    shards = json.loads(index_path.read_text())["shards"]
    fmt = "parquet" if any(s["format"] == "parquet" for s in shards) else "wds"
    samples = []
    for s in shards:
        if s["format"] != fmt or (split and s["split"] != split):
            continue
        read = read_parquet_shard if fmt == "parquet" else read_wds_shard
        samples += read(Path(out) / s["file"])[: n - len(samples)]
        if len(samples) >= n:
            break
    if not samples:
        raise ValueError(f"{out} has no samples{f' in split {split}' if split else ''}")
    write_bytes_atomic(Path(target), encode_png(contact_sheet(samples)))
    return len(samples)
