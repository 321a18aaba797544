"""Does MPI pre-trained on our shards help a robot? The whole chain, measured against its baselines.

    python benchmarks/downstream.py [--world-episodes 40] [--world-tasks T,...] [--steps 1500]
        [--pretrain-seeds 21,22,23] [--ablations] [--hands] [--random-looks] [--tasks assembly-v3,...] [--demos 25]
        [--episodes 25] [--bc-seeds 3] [--horizon 200] [--bc-steps 2000] [--features aggregate|tokens|pcmap]
        [--shift none|appearance] [--benchmark-seed 0] [--gate] [--scale 10,40,160] [--workers N] [--work DIR]

1. `mpi-data synth-robot`: Meta-World scripted episodes of the robot world's tasks (none of them an evaluation
   task), contact from the physics, written as an Ego4D root (with `--random-looks` a second one, `--appearance
   random`);
2. `ingest` into shards (a fifth of the episodes in val);
3. pre-training of `pipelines/mpi-robot.toml` for `--steps` steps, once per pre-training seed (and per seed on the
   random-look world), with `--ablations` also once per ablation (`ABLATIONS`: `mpi-data ablate`'s flags, seed 21),
   and with `--hands` on the synthetic hand world (the cross-domain row, `benchmarks/learning.py`'s world), all in
   parallel processes of one thread; each is scored on its val split with the where-to-interact probe against the
   mean box, and by its held-out losses against their baselines (L_pred against the best trivial predictor);
4. `eval metaworld` on the held-out evaluation tasks with, as rows: state, pixels, conv (a ConvNet trained from
   scratch with augmentation), the same architecture at random init, and each pre-trained encoder;
5. the table (mean success over tasks with its Wilson interval, the mean over tasks of the effective rank of the
   row's demonstration features, and each row's time: the wall seconds of its policies summed over the workers,
   and per episode) and the paired differences of every pre-trained row against random init, pixels and conv, and
   of each ablation against the full model of its seed (mean over tasks, bootstrap interval over seeds and
   positions, the sign-flip p over (task, BC seed) clusters), with the target: every robot-pretrained seed at least
   random init + 0.10 and above pixels and conv, each interval above 0.

With `--scale 10,40,160` it runs the data-scale curve instead (`run_the_curve`): a world of each size, rendered at
its keyframes only, pre-trained at --steps and at --steps scaled with the data, each scored by the gate and by
shifted pcmap success against random init, drawn as WORK/data-scale.png.

Evaluation positions are MT1 benchmark seed 0, and nothing is tuned on them. The defaults are the settings of the
tables in docs/eval.md (all rows: `--ablations --hands`; intervals of about ±0.06: `--bc-seeds 6`): the world size
(40 episodes per task rather than 10) and the features (ṽ rather than the tokens) were chosen on `--benchmark-seed
1`, whose positions are all different. Everything is kept under --work and reused by a rerun (the world, the build,
the runs, the demonstrations and each policy's outcome), so adding `--ablations` to a finished table rolls out only
the new rows. Exit status 1 when the target is missed.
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
ABLATIONS = {"prediction-only": {"decoder": "prediction"}, "detection-only": {"decoder": "detection"},
             "language-off": {"language": "off"}}
"""The paper's ablations as `mpi-data ablate` flags (`pipelines/ablations.toml`), pre-trained like the full model."""
ABLATION_SEED = 21
FULL = f"robot-pretrained-seed{ABLATION_SEED}"
BASELINES = ("state", "random-init", "pixels", "conv")
"""The rows without pre-training; every other row is compared with the last three."""
"""The full model the ablation rows are also compared with (the same seed)."""


def build_robot_world(work: Path, episodes: int, tasks: tuple[str, ...] | None = None, appearance: str = "default",
                      render: str = "every") -> Path:
    from mpi_data.ingest import ingest
    from mpi_data.ingest.config import IngestConfig, Recipe
    from mpi_data.synth.robot import TRUTH_FILE, RobotWorldConfig, write_robot_world

    name = (f"robot-{episodes}" + (f"-{len(tasks)}tasks" if tasks else "")
            + ("" if appearance == "default" else f"-{appearance}-looks") + ("" if render == "every" else f"-{render}"))
    root, out = work / name, work / f"{name}-build"
    if not (root / TRUTH_FILE).exists():
        t = time.perf_counter()
        write_robot_world(RobotWorldConfig(root=root, episodes=episodes, appearance=appearance, render=render,
                                           **({"tasks": tasks} if tasks else {})))
        print(f"synth-robot: {episodes} episodes per task in {time.perf_counter() - t:.0f} s", flush=True)
    if not (out / "index.json").exists():
        t = time.perf_counter()
        result = ingest(Recipe(ingest=IngestConfig(root=root, val_fraction=0.2)), out)
        print(f"ingest: {result.accepted} samples ({result.by_split}) in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def pretrain(shards: Path, run: Path, steps: int, seed: int, flags: dict | None = None, recipe: Path = RECIPE
             ) -> Path:
    """Train the recipe with the ablation `flags` (`mpi-data ablate`'s: `decoder`, `language`, ...; kept when already
    trained) and print its probe against the mean box and its held-out losses against their baselines."""
    from mpi_data.report.terminal import held_out_line
    from mpi_data.train.config import load_train_config
    from mpi_data.train.heldout import checkpoint_held_out
    from mpi_data.train.loop import train
    from mpi_data.train.probe import ProbeConfig, probe

    ckpt = run / "last.pt"
    if not ckpt.exists():
        cfg = load_train_config(recipe, {"max_steps": steps, "checkpoint_every": steps, "seed": seed,
                                         "log_every": max(1, steps // 10), **(flags or {})})
        t = time.perf_counter()
        train(cfg, shards, run)
        print(f"pre-train {run.name}: {steps} steps in {time.perf_counter() - t:.0f} s", flush=True)
    r = probe(ckpt, shards, ProbeConfig(val_split="val", device="cpu"))
    print(f"  probe {run.name} ({r.val_source}, {r.n_val} samples): mean IoU {r.mean_iou:.3f} against the mean "
          f"box's {r.baseline_mean_iou:.3f}", flush=True)
    print(f"  {run.name} {held_out_line(checkpoint_held_out(ckpt, shards, 'val'))}", flush=True)
    return ckpt


def _pretrain_job(job: tuple[str, str, str, int, int, dict]) -> str:
    _, shards, run, steps, seed, flags = job
    return str(pretrain(Path(shards), Path(run), steps, seed, flags))


def _difference(paired: dict, a: str, b: str) -> tuple[float, float, float, float]:
    """Row a minus row b: (mean difference, interval low, high, clustered p); the result holds each pair once."""
    p, sign = (paired[(a, b)], 1.0) if (a, b) in paired else (paired[(b, a)], -1.0)
    flip = [sign * p[k] + 0.0 for k in ("diff", "ci_low", "ci_high")]  # + 0.0: no "-0.000"
    return flip[0], *sorted(flip[1:]), p["p_value"]


def run_the_gate(args: argparse.Namespace, rows: dict[str, str]) -> int:
    """The gate on every row but state, pixels and conv (pixels stays as a reference), with aggregate and pcmap."""
    from mpi_data.eval import MetaWorldConfig
    from mpi_data.eval.gate import run_gate
    from mpi_data.report.terminal import Bars

    seed = args.benchmark_seed or 1  # never the table's positions
    settings = {"demos": args.demos, "episodes": args.episodes, "bc": {"steps": args.bc_steps}, "benchmark_seed": seed}
    if args.tasks:
        settings["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    specs = [spec for name, spec in rows.items() if name not in ("state", "conv")]
    t = time.perf_counter()
    with Bars(every=60) as bars:
        result = run_gate(MetaWorldConfig(**settings), specs, ["aggregate", "pcmap"], args.work / "gate",
                          args.work / "demos", progress=bars.update, workers=args.workers)
    names = {spec: name for name, spec in rows.items()}
    print(f"\ngate on MT1 seed {seed} in {time.perf_counter() - t:.0f} s\n")
    print(f"{'row (features)':<44}{'action error shifted':>22}{'clean':>8}{'object R² shifted':>19}{'clean':>8}"
          f"{'rank':>7}")
    for row in result["rows"].values():
        label = f"{names.get(row['encoder'], row['encoder'])} ({row['features']})"
        print(f"{label:<44}{row['action_error']:>22.3f}{row['action_error_clean']:>8.3f}{row['object_r2']:>19.3f}"
              f"{row['object_r2_clean']:>8.3f}{row['feature_rank']:>7.1f}")
    return 0


def run_the_curve(args: argparse.Namespace, world_tasks: tuple[str, ...] | None) -> int:
    """The data-scale curve (the paper's "Data Regime" ablation): worlds of each `--scale` size (rendered at their
    keyframes only, `synth-robot --render keyframes`), each pre-trained (seed: the first of --pretrain-seeds) for
    --steps steps and for --steps scaled by size / --world-episodes; then, per run and for random init, the gate's
    numbers (pcmap, MT1 seed 1) and pcmap success under --shift appearance on --benchmark-seed's positions. Writes
    WORK/data-scale.json and WORK/data-scale.png."""
    from mpi_data.engines import run_tasks
    from mpi_data.eval import MetaWorldConfig, evaluate_metaworld
    from mpi_data.eval.gate import run_gate
    from mpi_data.eval.report import draw_scale_chart
    from mpi_data.report.terminal import Bars

    seed = int(args.pretrain_seeds.split(",")[0])
    sizes = sorted({int(n) for n in args.scale.split(",") if n})
    jobs = []
    for n in sizes:
        shards = build_robot_world(args.work, n, world_tasks, render="keyframes")
        for regime, steps in (("equal", args.steps), ("scaled", max(1, round(args.steps * n / args.world_episodes)))):
            run = args.work / f"run-{shards.name.removesuffix('-build')}-{steps}-seed{seed}"
            jobs.append((n, regime, str(shards), str(run), steps, seed))
    runs = {run: (f"{n} episodes, {steps} steps", shards, run, steps, seed, {})
            for n, _, shards, run, steps, seed in jobs}
    done: dict[str, str] = {}   # the same run serves both regimes where the scaled steps are --steps
    run_tasks(_pretrain_job, list(runs.values()), lambda job, ckpt: done.__setitem__(job[2], ckpt),
              workers=args.workers, what="pre-training", name=lambda job: job[0], preload=["mpi_data.train.loop"])
    random_init = f"random:{RECIPE}"
    specs = [random_init, *done.values()]
    common = {"demos": args.demos, "bc": {"steps": args.bc_steps}, "features": "pcmap"}
    if args.tasks:
        common["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    with Bars(every=60) as bars:
        gate = run_gate(MetaWorldConfig(**common, episodes=args.episodes, benchmark_seed=args.benchmark_seed or 1),
                        specs, ["pcmap"], args.work / "curve-gate", args.work / "demos", progress=bars.update,
                        workers=args.workers)
        cfg = MetaWorldConfig(**common, episodes=args.episodes, seeds=args.bc_seeds, horizon=args.horizon,
                              benchmark_seed=args.benchmark_seed, shift="appearance")
        result = evaluate_metaworld(cfg, specs, args.work / "eval", args.work / "demos", progress=bars.update,
                                    workers=args.workers)
    gates = {row["encoder"]: row for row in gate["rows"].values()}
    points = []
    for n, regime, _, run, steps, _ in jobs:
        spec = done[run]
        points.append({"episodes": n, "regime": regime, "steps": steps, "checkpoint": spec,
                       "success": result["encoders"][spec]["mean"], "gate": _gate_numbers(gates[spec])})
    reference = {"success": result["encoders"][random_init]["mean"], "gate": _gate_numbers(gates[random_init])}
    paired = {(p["a"], p["b"]): p for p in result["paired"]}
    print(f"\n{'world (episodes per task), steps':<36}{'success shifted [95% CI]':>26}{'- random init [95% CI]':>28}"
          f"{'p':>9}{'action err shifted':>20}{'object R² shifted':>19}{'rank':>7}")
    for point in points:
        diff, low, high, p_value = _difference(paired, point["checkpoint"], random_init)
        point["minus_random_init"] = {"diff": diff, "ci_low": low, "ci_high": high, "p_value": p_value}
        m, g = point["success"], point["gate"]
        label = f"{point['episodes']}, {point['regime']} steps ({point['steps']})"
        print(f"{label:<36}{m['rate']:>8.3f} [{m['ci_low']:.3f}, {m['ci_high']:.3f}]"
              f"{diff:>+12.3f} [{low:+.3f}, {high:+.3f}]"
              f"{p_value:>9.3g}{g['action_error']:>20.3f}{g['object_r2']:>19.3f}{g['feature_rank']:>7.1f}")
    m, g = reference["success"], reference["gate"]
    print(f"{'random init':<36}{m['rate']:>8.3f} [{m['ci_low']:.3f}, {m['ci_high']:.3f}]{'':>28}{'':>9}"
          f"{g['action_error']:>20.3f}{g['object_r2']:>19.3f}{g['feature_rank']:>7.1f}")
    curve = {"config": cfg.model_dump(mode="json"), "gate_seed": gate["config"]["benchmark_seed"], "points": points,
             "random_init": reference}
    (args.work / "data-scale.json").write_text(json.dumps(curve, indent=1) + "\n")
    print(f"\nwrote {draw_scale_chart(curve, args.work / 'data-scale.png')} and {args.work / 'data-scale.json'}")
    return 0


def _gate_numbers(row: dict) -> dict:
    from mpi_data.eval.gate import SCORES

    return {k: row[k] for k in SCORES}


def main() -> None:
    from mpi_data.eval import MetaWorldConfig, evaluate_metaworld
    from mpi_data.report.terminal import Bars

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world-episodes", type=int, default=40)
    ap.add_argument("--world-tasks", default=None, help="robot-world tasks, comma separated (default: all of them)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--pretrain-seeds", default="21,22,23")
    ap.add_argument("--tasks", default=None, help="evaluation tasks, comma separated (default: the paper's five)")
    ap.add_argument("--demos", type=int, default=25)
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--bc-seeds", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=200)
    ap.add_argument("--bc-steps", type=int, default=2000)
    ap.add_argument("--features", choices=("aggregate", "tokens", "pcmap"), default="aggregate",
                    help="what an encoder gives the policy (eval metaworld --features)")
    ap.add_argument("--shift", choices=("none", "appearance"), default="none",
                    help="evaluation episodes as the demonstrations look, or each with its own look "
                    "(eval metaworld --shift)")
    ap.add_argument("--benchmark-seed", type=int, default=0, help="MT1 seed of the positions: 0 to report, "
                    "another to tune on")
    ap.add_argument("--ablations", action="store_true", help="add the rows of prediction-only, detection-only and "
                    "language-off pre-training (seed 21)")
    ap.add_argument("--hands", action="store_true", help="add the row pre-trained on the synthetic hand world")
    ap.add_argument("--random-looks", action="store_true", help="add, per pre-training seed, a row pre-trained on the "
                    "robot world with random looks (synth-robot --appearance random)")
    ap.add_argument("--gate", action="store_true", help="after pre-training, run the gate (mpi_data/eval/gate.py: "
                    "no rollouts, MT1 seed 1 unless --benchmark-seed names another non-zero one) on random init and "
                    "every pre-trained row, with aggregate and pcmap, print its table and stop")
    ap.add_argument("--scale", default=None, help="world sizes (episodes per task), comma separated, e.g. 10,40,160: "
                    "run the data-scale curve instead of the table (see run_the_curve) and stop")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mpi-data-bench-downstream")
    args = ap.parse_args()

    world_tasks = tuple(t for t in args.world_tasks.split(",") if t) if args.world_tasks else None
    if args.scale:
        sys.exit(run_the_curve(args, world_tasks))
    shards = build_robot_world(args.work, args.world_episodes, world_tasks)
    rows = {"state": "state", "pixels": "pixels", "conv": "conv", "random-init": f"random:{RECIPE}"}
    from mpi_data.engines import run_tasks

    world = shards.name.removesuffix("-build")
    jobs = [(f"robot-pretrained-seed{seed}", str(shards), str(args.work / f"run-{world}-{args.steps}-seed{seed}"),
             args.steps, seed, {}) for seed in (int(s) for s in args.pretrain_seeds.split(",") if s)]
    if args.ablations:
        jobs += [(f"robot-{name}", str(shards), str(args.work / f"run-{world}-{args.steps}-{name}"), args.steps,
                  ABLATION_SEED, flags) for name, flags in ABLATIONS.items()]
    if args.random_looks:
        looks = build_robot_world(args.work, args.world_episodes, world_tasks, appearance="random")
        looks_world = looks.name.removesuffix("-build")
        jobs += [(f"robot-looks-pretrained-seed{seed}", str(looks),
                  str(args.work / f"run-{looks_world}-{args.steps}-seed{seed}"), args.steps, seed, {})
                 for seed in (int(s) for s in args.pretrain_seeds.split(",") if s)]
    if args.hands:
        from benchmarks.learning import Budget, build_world

        hands = build_world(args.work, Budget())
        jobs.append(("hands-pretrained", str(hands), str(args.work / f"run-hands-{args.steps}"), args.steps,
                     ABLATION_SEED, {}))
    done: dict[str, str] = {}
    run_tasks(_pretrain_job, jobs, lambda job, ckpt: done.__setitem__(job[0], ckpt), workers=args.workers,
              what="pre-training", name=lambda job: job[0], preload=["mpi_data.train.loop"])
    rows.update({job[0]: done[job[0]] for job in jobs})

    if args.gate:
        sys.exit(run_the_gate(args, rows))
    settings = {"demos": args.demos, "episodes": args.episodes, "seeds": args.bc_seeds, "horizon": args.horizon,
                "bc": {"steps": args.bc_steps}, "features": args.features, "benchmark_seed": args.benchmark_seed,
                "shift": args.shift}
    if args.tasks:
        settings["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    cfg = MetaWorldConfig(**settings)
    t = time.perf_counter()
    with Bars(every=60) as bars:  # a line a minute: demonstrations, then policies done / total
        result = evaluate_metaworld(cfg, list(rows.values()), args.work / "eval", args.work / "demos",
                                    progress=bars.update, workers=args.workers)
    print(f"\nevaluated {len(rows)} rows x {len(cfg.tasks)} tasks in {time.perf_counter() - t:.0f} s on "
          f"{result['workers']} workers ({cfg.demos} demos, {cfg.episodes} episodes x {cfg.seeds} BC seeds per task, "
          f"at most {cfg.horizon} steps)\n")
    names = {spec: name for name, spec in rows.items()}
    print(f"{'row':<28}{'mean success [95% CI]':>26}{'feature rank':>14}{'wall s':>9}{'s/episode':>11}")
    for spec, row in result["encoders"].items():
        m, rank = row["mean"], sum(t["feature_rank"] for t in row["tasks"].values()) / len(row["tasks"])
        print(f"{names.get(spec, spec):<28}{m['rate']:>8.3f} [{m['ci_low']:.3f}, {m['ci_high']:.3f}]{rank:>14.1f}"
              f"{row['wall_s']:>9.0f}{row['wall_s'] / m['trials']:>11.2f}")
    paired = {(p["a"], p["b"]): p for p in result["paired"]}
    print(f"\n{'paired difference a - b':<52}{'diff [95% CI]':>26}{'p (clustered)':>15}")
    met = True
    for name, spec in rows.items():
        if name in BASELINES:
            continue
        bases = [*BASELINES[1:]] + ([FULL] if name.removeprefix("robot-") in ABLATIONS and FULL in rows else [])
        for base in bases:
            diff, low, high, p_value = _difference(paired, spec, rows[base])
            print(f"{name + ' - ' + base:<52}{diff:>+8.3f} [{low:+.3f}, {high:+.3f}]{p_value:>15.3g}")
            if name.startswith("robot-pretrained") and base != FULL:
                met &= low > 0 and (diff >= TARGET if base == "random-init" else True)
    print(f"\ntarget (every robot-pretrained row at least random-init + {TARGET:.2f}, and above pixels and conv, each "
          f"with its interval above 0): {'met' if met else 'MISSED'}")
    (args.work / "downstream.json").write_text(json.dumps({"rows": rows, "result": result}, indent=1) + "\n")
    sys.exit(0 if met else 1)


if __name__ == "__main__":
    main()
