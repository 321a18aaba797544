"""End-to-end ingest throughput with 1 and 2 workers, and peak RSS per frame-extraction worker.

    python benchmarks/ingest.py [--videos 2 6] [--seconds 60] [--width 640 --height 480]

For each video count a synthetic root is generated (kept under --work), then built from scratch with --workers 1 and
--workers 2, each build in a fresh process. Prints samples/s, the 2-worker speed-up, and the peak RSS of the
frame-extraction workers (with 1 worker the extraction runs in the main process, so that figure is the whole
process); memory should stay flat as the number of videos grows.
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


def _child(root: str, out: str, workers: int) -> dict:
    import shutil

    from mpi_data.ingest import ingest
    from mpi_data.records import IngestConfig, Recipe

    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    result = ingest(Recipe(ingest=IngestConfig(root=Path(root))), Path(out), workers=workers)
    return {"seconds": time.perf_counter() - t, "samples": result.accepted, "rss_mb": result.peak_worker_rss / 2**20}


def run(root: Path, out: Path, workers: int) -> dict:
    code = (f"import json, sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'benchmarks')!r}]; import ingest as b; "
            f"print(json.dumps(b._child({str(root)!r}, {str(out)!r}, {workers})))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--videos", type=int, nargs="+", default=[2, 6])
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-ingest")
    args = ap.parse_args()
    from mpi_data.synth import SynthConfig, generate

    rows = []
    for n in args.videos:
        root = args.work / f"root-{n}-{args.width}x{args.height}-{args.seconds:g}"
        if not (root / "synth_truth.json").exists():
            t = time.perf_counter()
            generate(SynthConfig(root=root, num_videos=n, video_seconds=args.seconds, width=args.width,
                                 height=args.height, texture=True))
            print(f"generated {n} videos in {time.perf_counter() - t:.0f} s", flush=True)
        one = run(root, args.work / "out", 1)
        two = run(root, args.work / "out", 2)
        rows.append((n, one, two))
    print(f"\n{'videos':>6} {'samples':>8} {'1 worker s/s':>13} {'2 workers s/s':>14} {'speed-up':>9} "
          f"{'RSS 1w MB':>10} {'RSS/worker 2w MB':>17}")
    for n, one, two in rows:
        a, b = one["samples"] / one["seconds"], two["samples"] / two["seconds"]
        print(f"{n:>6} {one['samples']:>8} {a:>13.1f} {b:>14.1f} {b / a:>9.2f} {one['rss_mb']:>10.0f} "
              f"{two['rss_mb']:>17.0f}")


if __name__ == "__main__":
    main()
