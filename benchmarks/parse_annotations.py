"""Time and peak memory of reading a large v2 `fho_main.json`: our streaming reader against `json.load`.

    python benchmarks/parse_annotations.py --actions 1000000 --baseline-actions 200000

Writes synthetic annotation files (no videos) of the given sizes under --work (kept between runs), then runs, each in
a fresh process so peak RSS is its own:
  ours      `mpi_data.ingest.ingest(..., manifest only)`: stream, validate, decide, write manifest/rejects Parquet
  baseline  `json.load` of the whole file, then a walk over every action (the ad-hoc script's first line)
and prints seconds, actions/s, peak RSS and the ratios at the size both ran on.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _child_ours(root: str, out: str) -> dict:
    import resource
    import shutil

    from mpi_data.ingest import ingest
    from mpi_data.records import IngestConfig, Recipe

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    result = ingest(Recipe(ingest=IngestConfig(root=Path(root))), Path(out), manifest_only=True)
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"seconds": dt, "actions": result.annotations.items_read, "accepted": result.accepted, "rss_mb": rss}


def _child_baseline(root: str, out: str) -> dict:
    import resource

    t = time.perf_counter()
    with open(Path(root) / "v2/annotations/fho_main.json") as f:
        data = json.load(f)
    n = 0
    for v in data["videos"]:
        for iv in v["annotated_intervals"]:
            for a in iv["narrated_actions"]:
                n += 1
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"seconds": dt, "actions": n, "rss_mb": rss}


def run_child(kind: str, root: Path, out: Path) -> dict:
    code = (
        f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(ROOT / 'benchmarks')!r});"
        f"import parse_annotations as b; print(json.dumps(b._child_{kind}({str(root)!r}, {str(out)!r})))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{kind} run failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def make_root(work: Path, n: int) -> Path:
    from mpi_data.synth import write_big_fho_main

    root = work / f"fho-{n}"
    path = root / "v2/annotations/fho_main.json"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        tmp = path.with_suffix(".tmp")
        write_big_fho_main(tmp, n)
        tmp.rename(path)
        print(f"wrote {path} ({path.stat().st_size / 1e9:.2f} GB) in {time.perf_counter() - t:.0f} s", flush=True)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actions", type=int, default=1_000_000, help="actions in the large file (ours only)")
    ap.add_argument("--baseline-actions", type=int, default=200_000, help="actions in the file both methods read")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-parse")
    args = ap.parse_args()
    sizes = sorted({args.baseline_actions, args.actions})
    rows = []
    for n in sizes:
        root = make_root(args.work, n)
        size_gb = (root / "v2/annotations/fho_main.json").stat().st_size / 1e9
        ours = run_child("ours", root, args.work / f"out-{n}")
        rows.append(("ours", n, size_gb, ours))
        if n == args.baseline_actions:
            base = run_child("baseline", root, args.work / f"out-{n}")
            rows.append(("json.load", n, size_gb, base))
    print(f"\n{'method':<10} {'actions':>9} {'file GB':>8} {'seconds':>8} {'actions/s':>10} {'peak RSS MB':>12}")
    for name, n, gb, r in rows:
        print(f"{name:<10} {n:>9} {gb:>8.2f} {r['seconds']:>8.1f} {r['actions'] / r['seconds']:>10.0f} {r['rss_mb']:>12.0f}")
    by = {(name, n): r for name, n, _, r in rows}
    n = args.baseline_actions
    o, b = by[("ours", n)], by[("json.load", n)]
    print(f"\nat {n} actions: time ours/json.load = {o['seconds'] / b['seconds']:.2f}, "
          f"peak RSS json.load/ours = {b['rss_mb'] / o['rss_mb']:.1f}x")
    if args.actions != n:
        big = by[("ours", args.actions)]
        print(f"ours at {args.actions} actions: {big['seconds']:.0f} s, peak RSS {big['rss_mb']:.0f} MB "
              f"(at {n}: {o['rss_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
