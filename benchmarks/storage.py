"""Reading a build from an object store against reading it from local disk.

    python benchmarks/storage.py [--samples 1000] [--batch 32] [--repeats 3] [--format parquet]

Writes the synthetic shards of `benchmarks/loader.py` (`--samples` samples of three 224x224 JPEGs) under --work,
starts a local S3 endpoint (moto's server, the one the tests use: `tests/s3.py`) and uploads the build to a bucket.
Then, each in a fresh process (torch and OpenCV single-threaded):
  shards-local / shards-s3   `read_shard` of every shard of the format: the bytes, sized and hashed (MB/s)
  loader-local / loader-s3   TripletStream + TripletLoader over the train split, num_workers=0: read and verify,
                             shuffle, decode, batch (samples/s)
Each reader first reads index.json; that first read (for s3: importing s3fs and aiobotocore, the session, the first
connection) is timed apart as `open`, and the rates are of what follows. Runs are paired: each repeat runs the local
and the s3 reader back to back, the s3 / local ratio is taken within a repeat, and its min and median over the
repeats are printed. The endpoint is on loopback and holds the objects in memory, so the ratio measures the cost of
the client path (HTTP, ranged GETs, s3fs) and of moto's server, not a network.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]


def _child(kind: str, out: str, fmt: str, batch: int) -> dict:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from mpi_data.loader.config import LoaderConfig
    from mpi_data.loader.dataset import TripletLoader, TripletStream
    from mpi_data.shards.index import read_index
    from mpi_data.shards.read import read_shard

    t = time.perf_counter()
    index = read_index(out)
    opened = time.perf_counter() - t
    t = time.perf_counter()
    if kind.startswith("shards"):
        n = sum(len(read_shard(out, s)) for s in index.shards if s.format == fmt)
    else:
        cfg = LoaderConfig(batch_size=batch, format=fmt, shuffle_buffer=256)
        n = sum(len(b["sample_id"]) for b in TripletLoader(TripletStream(out, "train", cfg), num_workers=0))
    return {"n": n, "seconds": time.perf_counter() - t, "open_s": opened}


def run(kind: str, out: str, fmt: str, batch: int, env: dict) -> dict:
    code = (f"import json, sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'benchmarks')!r}]; import storage as b; "
            f"print(json.dumps(b._child({kind!r}, {out!r}, {fmt!r}, {batch})))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env})
    if res.returncode:
        raise SystemExit(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3, help="paired rounds: local and s3 back to back in each")
    ap.add_argument("--format", choices=("parquet", "wds"), default="parquet")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-storage")
    args = ap.parse_args()

    from loader import make_dataset

    from tests.s3 import apply_env, start_s3, upload_folder

    local = args.work / f"ds-{args.samples}"
    if not (local / "index.json").exists():
        make_dataset(local, args.samples)
    server = start_s3()
    try:
        apply_env(server.env)
        url = f"{server.bucket()}/build"
        upload_folder(local, url)
        rounds = []
        for _ in range(args.repeats):  # paired: local then s3, back to back
            rounds.append({f"{what}-{where}": run(f"{what}-{where}", str(local) if where == "local" else url,
                                                  args.format, args.batch, server.env)
                           for what in ("shards", "loader") for where in ("local", "s3")})
    finally:
        server.stop()

    mb = sum(s["bytes"] for s in json.loads((local / "index.json").read_text())["shards"]
             if s["format"] == args.format) / 2**20
    print(f"\n{args.samples} samples, {args.format} shards ({mb:.1f} MB), batch {args.batch}, {args.repeats} paired "
          f"repeats; S3 = moto on loopback")
    for what, unit in (("shards", "MB/s"), ("loader", "samples/s")):
        def rate(r: dict) -> float:
            return (r["n"] / 2**20 if what == "shards" else r["n"]) / r["seconds"]

        local_rate = statistics.median(rate(r[f"{what}-local"]) for r in rounds)
        s3_rate = statistics.median(rate(r[f"{what}-s3"]) for r in rounds)
        ratio = [rate(r[f"{what}-s3"]) / rate(r[f"{what}-local"]) for r in rounds]
        print(f"{what:<7} local {local_rate:8.1f} {unit}, s3 {s3_rate:8.1f} {unit}; s3 / local min {min(ratio):.3f}, "
              f"median {statistics.median(ratio):.3f}")
    for where in ("local", "s3"):
        opens = [r[f"{what}-{where}"]["open_s"] for r in rounds for what in ("shards", "loader")]
        print(f"open (first index.json read) {where}: median {statistics.median(opens):.3f} s")


if __name__ == "__main__":
    main()
