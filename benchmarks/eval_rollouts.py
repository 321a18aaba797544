"""Rollouts of the Meta-World evaluation: episodes one at a time (the encoder sees one frame per call) against the
same episodes in lock step (`metaworld.rollouts`: one batched encoder call per step, one renderer for all).

    python benchmarks/eval_rollouts.py [--task drawer-open-v3] [--episodes 10] [--horizon 60] [--repeats 3]

The policy is a random-init encoder of `pipelines/mpi-robot.toml` (ṽ + proprioception, as an evaluation row sees)
followed by a fixed random linear map to the action, so every episode runs to the horizon and both ways do the same
steps; the outcomes are checked equal. Each repeat runs both ways back to back on one torch thread; the ratio is
taken per repeat, and its min and median are printed with the seconds per episode-step of each.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="drawer-open-v3")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--horizon", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import numpy as np
    import torch

    from mpi_data.eval.config import POSITIONS
    from mpi_data.eval.metaworld import TaskWorld, rollouts
    from mpi_data.eval.observations import make_observer

    torch.set_num_threads(1)
    observer = make_observer(f"random:{ROOT / 'pipelines' / 'mpi-robot.toml'}", Path(tempfile.mkdtemp()))
    world = TaskWorld(args.task, 0, "corner", 224)
    worlds = [world] + [world.twin() for _ in range(args.episodes - 1)]
    positions = list(range(POSITIONS - args.episodes, POSITIONS))
    weights = None

    def act(frames, states):
        nonlocal weights
        features = observer.encode(frames, states)
        if weights is None:
            weights = np.random.default_rng(0).normal(0, 0.05, (features.shape[1], 4)).astype(np.float32)
        return np.tanh(features @ weights)

    def one_by_one():
        return [rollouts(worlds[:1], [p], act, args.horizon, frames=True)[0] for p in positions]

    def lock_step():
        return rollouts(worlds, positions, act, args.horizon, frames=True)

    steps = args.episodes * args.horizon
    ratios, times = [], {"one by one": [], "lock step": []}
    try:
        for _ in range(args.repeats):
            t = time.perf_counter()
            a = one_by_one()
            times["one by one"].append(time.perf_counter() - t)
            t = time.perf_counter()
            b = lock_step()
            times["lock step"].append(time.perf_counter() - t)
            assert a == b, (a, b)
            ratios.append(times["one by one"][-1] / times["lock step"][-1])
    finally:
        for w in reversed(worlds):
            w.close()
    print(f"{args.task}: {args.episodes} episodes x {args.horizon} steps, 224x224 frames, random-init "
          f"mpi-robot encoder, one thread, {args.repeats} repeats")
    for name, ts in times.items():
        print(f"  {name:<11} median {statistics.median(ts):6.1f} s   {1e3 * statistics.median(ts) / steps:5.1f} ms "
              "per episode-step")
    print(f"  speed-up of lock step: min {min(ratios):.2f}x, median {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
