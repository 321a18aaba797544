"""CPU seconds of a command's start: `mpi-data --version` and `mpi-data validate` on a small build, each beside
`python -c pass`, the floor of any Python command.

    python benchmarks/startup.py [--repeats 10] [--work /tmp/mpi-data-startup] [--mpi-data PATH]

--mpi-data names the console script to time (default: the one installed beside this interpreter), so the same
script times another checkout's install. The small build (the synthetic world: 2 videos of 40 s at 320x240,
ingested) is made under --work on first use and kept. Each repeat runs `python -c pass`, `--version` and
`validate` back to back, each in a fresh process whose CPU time (user + system) is its own; the
ratio of each command to `python -c pass` is taken within the repeat. Printed: each method's min and median CPU
seconds, and the min and median of the ratios.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def cpu_seconds(argv: list[str]) -> float:
    """User + system CPU seconds of one run of `argv`, which must exit 0 (the children's CPU before and after it:
    one child runs at a time)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} exited {res.returncode}: {res.stderr.decode()[-2000:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def small_build(mpi_data: str, work: Path) -> Path:
    root, out = work / "root", work / "out"
    if not (out / "index.json").is_file():
        subprocess.run([mpi_data, "synth", str(root), "--num-videos", "2", "--seconds", "40", "--width", "320",
                        "--height", "240"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        subprocess.run([mpi_data, "ingest", str(root), str(out), "--overwrite"], check=True, stderr=subprocess.DEVNULL,
                       stdout=subprocess.DEVNULL)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mpi-data-startup"))
    ap.add_argument("--mpi-data", default=str(BIN / "mpi-data"), help="the console script to time")
    args = ap.parse_args()
    out = small_build(args.mpi_data, args.work)
    methods = {"python -c pass": [sys.executable, "-c", "pass"],
               "mpi-data --version": [args.mpi_data, "--version"],
               "mpi-data validate": [args.mpi_data, "validate", str(out)]}
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(args.repeats):
        for name, argv in methods.items():
            times[name].append(cpu_seconds(argv))
    print(f"{args.mpi_data}, {args.repeats} repeats, CPU seconds (user + system) per run")
    floor = times["python -c pass"]
    for name, ts in times.items():
        line = f"  {name:20s} min {min(ts):.3f}  median {statistics.median(ts):.3f}"
        if name != "python -c pass":
            ratios = [t / f for t, f in zip(ts, floor)]
            line += f"   / python -c pass: min {min(ratios):.1f}x  median {statistics.median(ratios):.1f}x"
        print(line)


if __name__ == "__main__":
    main()
