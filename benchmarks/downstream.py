"""Does MPI pre-trained on our shards help a robot? The whole chain, measured against its baselines.

    python benchmarks/downstream.py [--world-episodes 20] [--steps 2000] [--pretrain-seeds 21,22,23]
                                    [--tasks assembly-v3,...] [--demos 25] [--episodes 25] [--bc-seeds 3]
                                    [--horizon 500] [--bc-steps 2000] [--hands] [--workers N] [--work DIR]

1. `mpi-data synth-robot`: Meta-World scripted episodes of the robot world's tasks (none of them an evaluation
   task), contact from the physics, written as an Ego4D root;
2. `ingest` into shards (a fifth of the episodes in val);
3. pre-training of `pipelines/mpi-robot.toml` for `--steps` steps, once per pre-training seed (the seeds in
   parallel processes, one thread each), each scored on val with the where-to-interact probe against the mean box;
4. `eval metaworld` on the held-out evaluation tasks with, as rows: state, pixels, the same architecture at random
   init, each pre-trained encoder, and with `--hands` the tiny recipe pre-trained on the synthetic hand world
   (the cross-domain row, `benchmarks/learning.py`'s world);
5. the table (mean success over tasks with its Wilson interval, and each row's time: the wall seconds of its
   policies summed over the workers, and per episode) and the paired
   differences of every pre-trained row against random init and pixels (mean over tasks, bootstrap interval over
   seeds and positions, McNemar's p), with the target: pre-trained beats both by >= 0.10, the interval excluding 0.

Evaluation positions are MT1 benchmark seed 0; nothing here is tuned on them (the settings are the evaluation's
defaults; tune on another `--benchmark-seed`). Everything is kept under --work and reused by a rerun (the world,
the build, the runs, the demonstrations). Exit status 1 when the target is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RECIPE = ROOT / "pipelines" / "mpi-robot.toml"
TARGET = 0.10


def build_robot_world(work: Path, episodes: int) -> Path:
    from mpi_data.ingest import ingest
    from mpi_data.records import IngestConfig, Recipe
    from mpi_data.synth.robot import TRUTH_FILE, RobotWorldConfig, write_robot_world

    root, out = work / f"robot-{episodes}", work / f"robot-{episodes}-build"
    if not (root / TRUTH_FILE).exists():
        t = time.perf_counter()
        write_robot_world(RobotWorldConfig(root=root, episodes=episodes))
        print(f"synth-robot: {episodes} episodes per task in {time.perf_counter() - t:.0f} s", flush=True)
    if not (out / "index.json").exists():
        t = time.perf_counter()
        result = ingest(Recipe(ingest=IngestConfig(root=root, val_fraction=0.2)), out)
        print(f"ingest: {result.accepted} samples ({result.by_split}) in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def pretrain(shards: Path, run: Path, steps: int, seed: int, recipe: Path = RECIPE) -> Path:
    """Train the recipe (kept when already trained) and print its probe against the mean box."""
    from mpi_data.train.config import load_train_config
    from mpi_data.train.loop import train
    from mpi_data.train.probe import ProbeConfig, probe

    ckpt = run / "last.pt"
    if not ckpt.exists():
        cfg = load_train_config(recipe, {"max_steps": steps, "checkpoint_every": steps, "seed": seed,
                                         "log_every": max(1, steps // 10)})
        t = time.perf_counter()
        train(cfg, shards, run)
        print(f"pre-train {run.name}: {steps} steps in {time.perf_counter() - t:.0f} s", flush=True)
    r = probe(ckpt, shards, ProbeConfig(val_split="val", device="cpu"))
    print(f"  probe {run.name} ({r.val_source}, {r.n_val} samples): mean IoU {r.mean_iou:.3f} against the mean "
          f"box's {r.baseline_mean_iou:.3f}", flush=True)
    return ckpt


def _pretrain_job(job: tuple[str, str, int, int]) -> str:
    shards, run, steps, seed = job
    return str(pretrain(Path(shards), Path(run), steps, seed))


def main() -> None:
    from mpi_data.eval import MetaWorldConfig, evaluate_metaworld

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world-episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--pretrain-seeds", default="21,22,23")
    ap.add_argument("--tasks", default=None, help="evaluation tasks, comma separated (default: the paper's five)")
    ap.add_argument("--demos", type=int, default=25)
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--bc-seeds", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--bc-steps", type=int, default=2000)
    ap.add_argument("--hands", action="store_true", help="add the row pre-trained on the synthetic hand world")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-downstream")
    args = ap.parse_args()

    shards = build_robot_world(args.work, args.world_episodes)
    rows = {"state": "state", "pixels": "pixels", "random-init": f"random:{RECIPE}"}
    from mpi_data.engines import run_tasks

    jobs = [(str(shards), str(args.work / f"run-robot-{args.steps}-seed{seed}"), args.steps, seed)
            for seed in (int(s) for s in args.pretrain_seeds.split(",") if s)]
    done: dict[int, str] = {}
    run_tasks(_pretrain_job, jobs, lambda job, ckpt: done.__setitem__(job[3], ckpt), workers=args.workers,
              what="pre-training", name=lambda job: f"seed {job[3]}", preload=["mpi_data.train.loop"])
    rows.update({f"robot-pretrained-seed{seed}": done[seed] for *_, seed in jobs})
    if args.hands:
        from benchmarks.learning import Budget, build_world

        hands = build_world(args.work, Budget())
        rows["hands-pretrained"] = str(pretrain(hands, args.work / f"run-hands-{args.steps}", args.steps, 21))

    settings = {"demos": args.demos, "episodes": args.episodes, "seeds": args.bc_seeds, "horizon": args.horizon,
                "bc": {"steps": args.bc_steps}}
    if args.tasks:
        settings["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    cfg = MetaWorldConfig(**settings)
    t = time.perf_counter()
    result = evaluate_metaworld(cfg, list(rows.values()), args.work / "eval", args.work / "demos",
                                workers=args.workers)
    print(f"\nevaluated {len(rows)} rows x {len(cfg.tasks)} tasks in {time.perf_counter() - t:.0f} s on "
          f"{result['workers']} workers ({cfg.demos} demos, {cfg.episodes} episodes x {cfg.seeds} BC seeds per task, "
          f"at most {cfg.horizon} steps)\n")
    names = {spec: name for name, spec in rows.items()}
    print(f"{'row':<28}{'mean success [95% CI]':>26}{'wall s':>9}{'s/episode':>11}")
    for spec, row in result["encoders"].items():
        m = row["mean"]
        print(f"{names.get(spec, spec):<28}{m['rate']:>8.3f} [{m['ci_low']:.3f}, {m['ci_high']:.3f}]"
              f"{row['wall_s']:>9.0f}{row['wall_s'] / m['trials']:>11.2f}")
    paired = {(p["a"], p["b"]): p for p in result["paired"]}
    print(f"\n{'paired difference a - b':<52}{'diff [95% CI]':>26}{'McNemar p':>11}")
    met = True
    for name, spec in rows.items():
        if not name.startswith(("robot-pretrained", "hands-pretrained")):
            continue
        for base in ("random-init", "pixels"):
            p = paired[(rows[base], spec)] if (rows[base], spec) in paired else None
            sign = -1.0 if p is not None else 1.0
            p = p or paired[(spec, rows[base])]
            diff, low, high = (sign * p["diff"], *sorted((sign * p["ci_low"], sign * p["ci_high"])))
            print(f"{name + ' - ' + base:<52}{diff:>+8.3f} [{low:+.3f}, {high:+.3f}]{p['p_mcnemar']:>11.3g}")
            if name.startswith("robot"):
                met &= diff >= TARGET and low > 0
    print(f"\ntarget (every robot-pretrained row beats random-init and pixels by >= {TARGET:.2f}, interval above 0): "
          f"{'met' if met else 'MISSED'}")
    (args.work / "downstream.json").write_text(json.dumps({"rows": rows, "result": result}, indent=1) + "\n")
    sys.exit(0 if met else 1)


if __name__ == "__main__":
    main()
