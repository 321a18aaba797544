"""Which samples each consumer (DDP rank x DataLoader worker) reads in an epoch.

The epoch's samples are the split's rows in a shard order shuffled by (seed, epoch); that sequence is cut into
`num_consumers` contiguous pieces of equal size (differing by at most one sample). So every sample is read exactly
once per epoch whatever the shard sizes, and more consumers than shards simply cut shards finer.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from mpi_data.records import in_fraction


@dataclass(frozen=True)
class ShardRef:
    file: Path
    format: str
    samples: int


@dataclass(frozen=True)
class Piece:
    """Rows `rows` (sorted) of shard `shard`."""

    shard: int
    rows: tuple[int, ...]


def list_shards(out: Path, split: str, fmt: str = "auto") -> list[ShardRef]:
    """The shards of one split of a build, in index order; `auto` prefers Parquet."""
    index_path = Path(out) / "index.json"
    if not index_path.exists():
        raise FileNotFoundError(f"{index_path} not found: --shards must name a finished mpi-data build")
    shards = json.loads(index_path.read_text())["shards"]
    formats = {s["format"] for s in shards}
    if fmt == "auto":
        fmt = "parquet" if "parquet" in formats else "wds"
    if fmt not in formats:
        raise ValueError(f"{out} has no {fmt} shards (it has: {', '.join(sorted(formats)) or 'none'})")
    refs = [ShardRef(Path(out) / s["file"], fmt, s["samples"]) for s in shards
            if s["format"] == fmt and s["split"] == split]
    if not refs:
        raise ValueError(f"{out} has no {split} samples")
    return refs


def sample_ids(out: Path, split: str) -> list[str]:
    """sample_ids of a split in shard order (the manifest is written in that order)."""
    table = pq.read_table(Path(out) / "manifest.parquet", columns=["sample_id", "split"])
    return [sid for sid, sp in zip(table["sample_id"].to_pylist(), table["split"].to_pylist()) if sp == split]


def select_rows(shards: list[ShardRef], ids: list[str] | None, fraction: float, seed: int) -> list[np.ndarray]:
    """Per shard, the row indices the run uses: all, or a deterministic `fraction` of samples by id hash."""
    if fraction >= 1.0:
        return [np.arange(s.samples) for s in shards]
    if ids is None or len(ids) != sum(s.samples for s in shards):
        raise ValueError("data_fraction < 1 needs manifest.parquet matching the shards")
    keep = np.array([in_fraction(sid, fraction, seed) for sid in ids])
    out, start = [], 0
    for s in shards:
        out.append(np.flatnonzero(keep[start:start + s.samples]))
        start += s.samples
    return out


def epoch_pieces(rows: list[np.ndarray], seed: int, epoch: int, num_consumers: int) -> list[list[Piece]]:
    """For each consumer, the pieces it reads this epoch, in order."""
    order = list(range(len(rows)))
    random.Random(f"{seed}:{epoch}:shards").shuffle(order)
    total = sum(len(rows[i]) for i in order)
    bounds = [c * total // num_consumers for c in range(num_consumers + 1)]
    pieces: list[list[Piece]] = [[] for _ in range(num_consumers)]
    pos = 0
    for i in order:
        r = rows[i]
        start = 0
        while start < len(r):
            c = next(k for k in range(num_consumers) if bounds[k] <= pos + start < bounds[k + 1])
            take = min(len(r) - start, bounds[c + 1] - (pos + start))
            pieces[c].append(Piece(i, tuple(int(x) for x in r[start:start + take])))
            start += take
        pos += len(r)
    return pieces


def consumer_sizes(rows: list[np.ndarray], num_consumers: int) -> list[int]:
    total = sum(len(r) for r in rows)
    return [(c + 1) * total // num_consumers - c * total // num_consumers for c in range(num_consumers)]
