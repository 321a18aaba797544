"""Loader throughput per core against plain webdataset and the JPEG-decode floor, the cost of verifying shards, and
peak RSS while reading.

    python benchmarks/loader.py [--samples 2000] [--batch 32] [--repeats 3]

Writes WebDataset and Parquet shards of `--samples` synthetic samples (three 224x224 JPEGs at q95 with a textured,
camera-like content, about the size of real frames) under --work, then, each in a fresh process pinned to one core
(torch, OpenCV and the decoder single-threaded):
  ours-wds / ours-parquet   TripletStream + TripletLoader, num_workers=0: read and verify, shuffle, decode 3 JPEGs
                            (simplejpeg, straight into the batch arrays), choose the target, the box, and batch
  webdataset                webdataset.WebDataset(tars).map(decode the 3 JPEGs with cv2 + to tensors), batched
  ours-*-unverified         the same loader with the shard's sha256 not computed (a plain read instead of the
                            hashing one): what verifying every shard as it is read costs
  floor                     cv2.imdecode of the same JPEG bytes, already in memory, nothing else
Runs are paired: each repeat runs every reader back to back, and every ratio (ours / floor, ours / webdataset,
verified / unverified) is taken within a repeat, where the machine's load is about the same for all readers; the
min and median of each ratio over the repeats are printed, with samples/s of each reader's median repeat.
Peak RSS is the VmHWM of each reader's own fresh process, at --samples and (one more paired round) 4x --samples:
it should not grow with the dataset, only with the shard size.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SLOTS = ("init", "trans", "final")


def make_dataset(out: Path, n: int, per_shard: int = 500) -> None:
    import cv2
    import numpy as np

    from mpi_data.records import Box, Frame, Geometry, Source, Text, TripletRecord
    from mpi_data.shards.tables import write_records
    from mpi_data.shards.writer import Sample, parquet_name, wds_name, write_parquet_shard, write_wds_shard

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (448, 448, 3), dtype=np.uint8), (0, 0), 3)
    records, shards, samples = [], [], []
    nshards = -(-n // per_shard)
    for i in range(n):
        images = {}
        for k, slot in enumerate(SLOTS):
            y, x = rng.integers(0, 224, 2)
            img = np.ascontiguousarray(base[y:y + 224, x:x + 224])
            images[slot] = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        box = Box(object_type="object_of_change", x0=50, y0=60, x1=120, y1=150)
        rec = TripletRecord(
            sample_id=f"v2_b{i:07d}", split="train",
            source=Source(dataset="ego4d-fho-v2", annotation_file="a.json", video_uid="v", clip_uid="c",
                          action_uid=f"b{i}", videos="clips", video_file="c.mp4", clip_offset=0, fps=30.0,
                          width=224, height=224),
            init=Frame(video_frame=i, clip_frame=i), trans=Frame(video_frame=i, clip_frame=i, boxes=[box]),
            final=Frame(video_frame=i, clip_frame=i, boxes=[box]),
            text=Text(caption="opens the drawer", caption_source="human"),
            geometry=Geometry(crop=(0, 0, 224, 224), size=(224, 224)),
        )
        samples.append(Sample(rec, images))
        records.append(rec)
        if len(samples) == per_shard or i == n - 1:
            k = len(shards) // 2
            shards.append(write_wds_shard(out, wds_name("train", k), "train", samples))
            shards.append(write_parquet_shard(out, parquet_name("train", k, nshards), "train", samples))
            samples = []
    write_records(out / "manifest.parquet", TripletRecord, records)
    n_samples = sum(s.samples for s in shards if s.format == "wds")
    totals = {"actions_read": n_samples, "accepted": n_samples, "rejected": 0, "rejected_by_reason": {}}
    (out / "index.json").write_text(json.dumps({"totals": totals, "shards": [s.to_json() for s in shards]}))


def _pin() -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _child(kind: str, out: str, batch: int) -> dict:
    _pin()
    import cv2
    import numpy as np
    import torch
    import webdataset as wds

    from mpi_data.loader.config import LoaderConfig

    from mpi_data.loader.dataset import TripletLoader, TripletStream
    from mpi_data.shards.read import iter_wds

    tars = sorted(str(p) for p in Path(out, "wds").glob("*.tar"))
    t = time.perf_counter()  # imports done: steady-state reading only
    n = 0
    if kind.startswith("ours"):
        fmt = kind.split("-")[1]
        if kind.endswith("-unverified"):
            import mpi_data.shards.read as shards_read  # where the loader's `read_rows` reads each shard

            shards_read.read_shard = lambda out, entry: (Path(out) / entry.file).read_bytes()
        cfg = LoaderConfig(batch_size=batch, format=fmt, shuffle_buffer=256)
        for b in TripletLoader(TripletStream(Path(out), "train", cfg), num_workers=0):
            n += len(b["sample_id"])
    elif kind == "webdataset":
        def dec(sample):
            imgs = [cv2.cvtColor(cv2.imdecode(np.frombuffer(sample[f"{s}.jpg"], np.uint8), cv2.IMREAD_COLOR),
                                 cv2.COLOR_BGR2RGB) for s in SLOTS]
            return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2), json.loads(sample["json"])

        ds = wds.WebDataset(tars, shardshuffle=False, nodesplitter=None, workersplitter=None).shuffle(256).map(dec)
        for b in ds.batched(batch, collation_fn=lambda xs: torch.stack([x[0] for x in xs])):
            n += len(b)
    else:  # floor: decode only, bytes already in memory
        blobs = [s[f"{slot}.jpg"] for tar in tars for s in iter_wds(Path(tar)) for slot in SLOTS]
        t = time.perf_counter()
        for data in blobs:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        n = len(blobs) // 3
    dt = time.perf_counter() - t
    return {"samples": n, "seconds": dt, "rss_mb": _peak_rss_mb()}


def _peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM: unlike ru_maxrss it is not inherited from the parent across exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def run(kind: str, out: Path, batch: int) -> dict:
    code = (f"import json, sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'benchmarks')!r}]; import loader as b; "
            f"print(json.dumps(b._child({kind!r}, {str(out)!r}, {batch})))")
    res = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3, help="paired rounds: every reader once per round")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-loader")
    args = ap.parse_args()
    kinds = ("floor", "webdataset", "ours-wds", "ours-wds-unverified", "ours-parquet", "ours-parquet-unverified")
    repeats: list[dict[str, dict]] = []  # per repeat, each reader's run
    rss_4x: dict[str, float] = {}
    for n, rounds in ((args.samples, args.repeats), (4 * args.samples, 1)):
        out = args.work / f"ds-{n}"
        if not (out / "index.json").exists() or "totals" not in json.loads((out / "index.json").read_text()):
            make_dataset(out, n)
        for _ in range(rounds):  # paired: every reader back to back in each repeat
            now = {k: run(k, out, args.batch) for k in kinds}
            if n == args.samples:
                repeats.append(now)
            else:
                rss_4x = {k: r["rss_mb"] for k, r in now.items()}

    def rate(r: dict) -> float:
        return r["samples"] / r["seconds"]

    def ratios(a: str, b: str) -> list[float]:
        """a's samples/s over b's, per repeat."""
        return [rate(now[a]) / rate(now[b]) for now in repeats]

    def spread(values: list[float]) -> str:
        return f"min {min(values):.3f}, median {statistics.median(values):.3f}"

    print(f"\none core, {args.samples} samples (3 x 224 JPEG q95 each), batch {args.batch}, "
          f"{len(repeats)} paired repeats")
    print(f"{'reader':<24} {'samples/s':>10} {'RSS MB':>8} {'RSS MB at 4x':>13}")
    for k in kinds:
        median = statistics.median(rate(now[k]) for now in repeats)
        rss = max(now[k]["rss_mb"] for now in repeats)
        print(f"{k:<24} {median:>10.0f} {rss:>8.0f} {rss_4x[k]:>13.0f}")
    for k in ("ours-wds", "ours-parquet"):
        print(f"{k}: / floor {spread(ratios(k, 'floor'))}; / webdataset {spread(ratios(k, 'webdataset'))}")
    for fmt in ("wds", "parquet"):
        # verified / unverified time = unverified / verified rate
        print(f"verifying {fmt} shards (size + sha256 while reading): time x "
              f"{spread(ratios(f'ours-{fmt}-unverified', f'ours-{fmt}'))}")


if __name__ == "__main__":
    main()
