"""The gate: a cheap check, without rollouts, of whether an encoder could help a policy under unseen appearance,
run before paying for the big table (`benchmarks/downstream.py --gate`).

On MT1 positions of a benchmark seed other than 0 (those of the table are never looked at), per task:

- the scripted demonstrations of positions 0 .. demos-1, clean, as the table's policies are trained on;
- the scripted trajectories of the held-out positions 50-episodes .. 49 replayed twice: clean, and under shifted
  looks (`appearance`, the look of each (seed, task, position)). The shift is visual only, so both replays take
  the same states and actions and differ in their frames alone.

Per encoder spec and `features` setting, three numbers, each the mean over tasks:

- `action_error`: the MSE of a policy head (`bc`, trained on the clean demonstrations as in the table, BC seed 0)
  on the actions of the shifted replays, over the MSE of predicting the demonstrations' mean action (1.0: the head
  learnt nothing that transfers; 0: it predicts the scripted policy). `action_error_clean` is the same on the clean
  replays, so the gap between them is what the shift costs;
- `object_r2`: R² of a ridge probe of the object's position (state 4:7) from the features alone (no
  proprioception), fitted on the clean demonstrations (ridge chosen by 5-fold cross-validation over whole
  demonstrations) and
  scored on the shifted replays (`object_r2_clean` on the clean ones);
- `feature_rank`: the effective rank of the clean demonstrations' features (`stats.effective_rank`).

Writes OUT/gate.json and OUT/gate.md.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mpi_data.eval.bc import train_bc
from mpi_data.eval.config import POSITIONS, Features, MetaWorldConfig
from mpi_data.eval.metaworld import (
    PROPRIO,
    Demo,
    EvalError,
    TaskWorld,
    cache_folder,
    check_tasks,
    load_demos,
)
from mpi_data.eval.observations import REFERENCE, make_observer
from mpi_data.eval.stats import effective_rank
from mpi_data.io import write_bytes_atomic

GATE_JSON, GATE_TABLE = "gate.json", "gate.md"
SCORES = ("action_error", "action_error_clean", "object_r2", "object_r2_clean", "feature_rank")
"""What a row of the gate holds, each the mean over tasks (see the module docstring)."""
OBJECT = slice(4, 7)
"""The object's position in Meta-World's state."""
FOLDS = 5
"""Cross-validation folds of the object probe's ridge, each a fifth of the demonstrations."""

Progress = Callable[[str, int, int], None]


def run_gate(cfg: MetaWorldConfig, encoders: Sequence[str], features: Sequence[Features], out: Path, cache: Path,
             progress: Progress | None = None, workers: int | None = None) -> dict:
    """The gate's numbers for every (encoder, features) pair; see the module docstring. Tasks are scored in
    `workers` processes (`engines.run_tasks`; None: one per core), each on one thread, so the numbers do not depend
    on `workers`."""
    from mpi_data.engines import run_tasks
    from mpi_data.eval.metaworld import import_metaworld

    if cfg.benchmark_seed == 0:
        raise EvalError("the gate never runs on benchmark seed 0: its positions are the table's; pass another "
                        "--benchmark-seed")
    import_metaworld()
    check_tasks(cfg.tasks)
    out, cache, started = Path(out), Path(cache), time.perf_counter()
    held = list(range(POSITIONS - cfg.episodes, POSITIONS))
    rows = {f"{spec} ({f})": {"encoder": spec, "features": f, "tasks": {}} for f in features for spec in encoders
            if spec not in REFERENCE or f == features[0]}  # the reference rows have their own features
    for row in rows.values():  # random-init checkpoints are made here, once, not by two workers at a time
        make_observer(row["encoder"], out / "encoders", cfg.device, row["features"])
    specs = tuple((name, row["encoder"], row["features"]) for name, row in rows.items())
    jobs = [_Task(task, cfg, specs, held, str(out / "encoders"), str(cache)) for task in cfg.tasks]
    scored: dict[str, dict[str, dict]] = {}

    def done(job: _Task, scores: dict[str, dict]) -> None:
        scored[job.task] = scores
        if progress is not None:
            progress("gate tasks", len(scored), len(jobs))

    run_tasks(_score_task, jobs, done, workers=workers, what="gate", name=lambda job: job.task,
              preload=["mpi_data.eval.gate"])
    for name, row in rows.items():
        row["tasks"] = {task: scored[task][name] for task in cfg.tasks}
        for key in SCORES:
            row[key] = float(np.mean([t[key] for t in row["tasks"].values()]))
    result = {"config": cfg.model_dump(mode="json"), "held_out_positions": held, "rows": rows,
              "wall_s": time.perf_counter() - started}
    out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out / GATE_JSON, (json.dumps(result, indent=1) + "\n").encode())
    write_bytes_atomic(out / GATE_TABLE, render_gate(result).encode())
    return result


@dataclass(frozen=True)
class _Task:
    """One task of the gate: its demonstrations and replays, scored under every row's (name, encoder, features)."""

    task: str
    cfg: MetaWorldConfig
    rows: tuple[tuple[str, str, Features], ...]
    held: list[int]
    encoders: str
    cache: str


def _score_task(job: _Task) -> dict[str, dict]:
    """The scores of every row on one task (run in a worker: `run_gate`)."""
    cfg, demos = job.cfg, {}
    for shift in ("none", "appearance"):
        world = TaskWorld(job.task, cfg.benchmark_seed, cfg.camera, cfg.image_size, cfg.quality, shift)
        folder = cache_folder(Path(job.cache), job.task, cfg.benchmark_seed, cfg.camera, cfg.image_size, cfg.quality,
                              shift)
        try:
            if shift == "none":
                demos["train"] = _good(load_demos(world, folder, range(cfg.demos))[0])
            demos[shift] = _good(load_demos(world, folder, job.held)[0])
        finally:
            world.close()
    return {name: _score(make_observer(spec, Path(job.encoders), cfg.device, features), demos, cfg)
            for name, spec, features in job.rows}


def _good(demos: list[Demo]) -> list[Demo]:
    return [d for d in demos if d.success]


def _score(observer, demos: dict[str, list[Demo]], cfg: MetaWorldConfig) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the table's policies train: the numbers do not depend on the machine's cores
    try:
        def encode(part: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            ds = demos[part]
            x = np.concatenate([observer.encode(d.frames if observer.frames else None, d.states) for d in ds])
            return (x.astype(observer.cache_dtype).astype(np.float32), np.concatenate([d.actions for d in ds]),
                    np.concatenate([d.states[:, OBJECT] for d in ds]))

        x, actions, objects = encode("train")
        folds = min(FOLDS, len(demos["train"]))
        groups = np.concatenate([np.full(len(d.actions), i % folds) for i, d in enumerate(demos["train"])])
        policy = train_bc(x, actions, cfg.bc, 0, observer.head)
        mean_action = actions.mean(axis=0)
        scores = {"feature_rank": effective_rank(x), "train_pairs": len(x)}
        alone = slice(None) if observer.name == "state" else slice(0, -PROPRIO)  # the features, no proprio
        probe = _object_probe(x[:, alone], objects, groups)
        for part, suffix in (("appearance", ""), ("none", "_clean")):
            hx, ha, ho = encode(part)
            chance = float(np.mean((ha - mean_action) ** 2))
            scores[f"action_error{suffix}"] = float(np.mean((policy.act(hx) - ha) ** 2)) / chance
            scores[f"object_r2{suffix}"] = probe(hx[:, alone], ho)
        return scores
    finally:
        torch.set_num_threads(threads)


def _object_probe(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> Callable[[np.ndarray, np.ndarray], float]:
    """A ridge probe of `y` from `x`, its ridge chosen by cross-validation over `groups` (folds of whole
    demonstrations, so no fold sees frames of a trajectory another holds); returns score(x, y) -> R²."""
    from mpi_data.train.probe import RIDGE_GRID, fit_ridge

    tx, ty = torch.from_numpy(x).double(), torch.from_numpy(y).double()

    def r2(head, xs: Tensor, ys: Tensor) -> float:
        weights, bias, mean, std = head
        pred = ((xs - mean) / std) @ weights + bias
        return float(1 - ((pred - ys) ** 2).sum() / ((ys - ys.mean(0)) ** 2).sum())

    best, best_r2 = RIDGE_GRID[-1], -np.inf
    for ridge in reversed(RIDGE_GRID):
        folds = [r2(fit_ridge(tx[groups != k], ty[groups != k], ridge), tx[groups == k], ty[groups == k])
                 for k in np.unique(groups)]
        if np.mean(folds) > best_r2 + 1e-12:
            best, best_r2 = ridge, float(np.mean(folds))
    head = fit_ridge(tx, ty, best)
    return lambda xs, ys: r2(head, torch.from_numpy(xs).double(), torch.from_numpy(ys).double())


def render_gate(result: dict) -> str:
    """The gate's Markdown table."""
    cfg = result["config"]
    lines = ["# The gate", "", "| encoder (features) | action error, shifted | clean | object R², shifted | clean "
             "| feature rank |", "|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        lines.append(f"| `{name}` | {row['action_error']:.3f} | {row['action_error_clean']:.3f} | "
                     f"{row['object_r2']:.3f} | {row['object_r2_clean']:.3f} | {row['feature_rank']:.1f} |")
    lines += ["", f"MT1 seed {cfg['benchmark_seed']}: heads and probes fitted on the clean demonstrations of "
              f"positions 0-{cfg['demos'] - 1}, scored on the scripted trajectories of positions "
              f"{POSITIONS - cfg['episodes']}-{POSITIONS - 1} replayed under shifted looks (and clean); mean over "
              f"{len(cfg['tasks'])} task(s). Action error: MSE over that of the demonstrations' mean action (lower "
              "is better, 1 = nothing learnt). Object R²: ridge probe of the object's position from the features "
              "without proprioception (higher is better).", ""]
    return "\n".join(lines)
