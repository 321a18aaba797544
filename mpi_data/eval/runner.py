"""`evaluate_metaworld`: frozen encoders -> behaviour cloning on scripted demonstrations -> Meta-World success.

For every task: the scripted demonstrations of start positions 0 .. demos-1 (cached, shared by all encoders);
then for every encoder spec (`mpi_data.eval.observations`) the features of every demonstration frame, and for each
of `seeds` seeds a `BCPolicy` trained on them and rolled out once from each held-out start position
50-episodes .. 49, until success or `horizon` steps. A task's score pools its seeds: successes / (episodes x
seeds), with a 95% Wilson interval; an encoder's mean pools all its tasks the same way. Scripted demonstrations
that fail are listed (`failed_positions`) and not cloned; a task none of whose demonstrations succeeded is listed
as not evaluated.

Writes OUT/metaworld.json (config, every count, CPU and wall time), OUT/metaworld.md (the table) and
OUT/metaworld.png (bars with their intervals), rewritten after every task so a long run shows its progress.
CPU time is the process's (all threads, OSMesa's included) spent on that encoder's rows: features, training and
rollouts; recording demonstrations is counted apart, per task.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mpi_data.eval.bc import BCConfig, train_bc
from mpi_data.eval.metaworld import (
    PAPER_TASKS,
    POSITIONS,
    Demo,
    EvalError,
    Quality,
    TaskWorld,
    cache_folder,
    check_tasks,
    load_demos,
    metaworld_version,
    rollout,
)
from mpi_data.eval.observations import Observer, make_observer
from mpi_data.eval.stats import paired_difference
from mpi_data.io import write_bytes_atomic

Progress = Callable[[str, int, int], None]
"""progress(phase, done, total), e.g. ('demos button-press-topdown-v3', 3, 25)."""
JSON, TABLE, CHART = "metaworld.json", "metaworld.md", "metaworld.png"
CONFIDENCE = 0.95


class MetaWorldConfig(BaseModel):
    """Everything that decides a Meta-World evaluation's numbers."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tasks: tuple[str, ...] = Field(PAPER_TASKS, min_length=1, description="Meta-World v3 task names "
                                   "(default: the paper's five)")
    demos: int = Field(25, ge=1, le=POSITIONS - 1, description="scripted demonstrations per task, from start "
                       "positions 0 .. demos-1")
    episodes: int = Field(25, ge=1, le=POSITIONS - 1, description="evaluation episodes per task and seed, from the "
                          "held-out start positions 50-episodes .. 49")
    seeds: int = Field(3, ge=1, le=100, description="policies trained per task and encoder (seeds 0 .. seeds-1)")
    camera: str = Field("corner", min_length=1, description="Meta-World camera the frames are rendered from")
    image_size: int = Field(224, ge=16, le=1024, description="rendered frame side in pixels (the feature API's "
                            "evaluation preprocessing then resizes and centre-crops them for the encoder)")
    quality: Quality = Field("fast", description="rendering: fast (no shadows, no multisampling; about 7x less CPU "
                             "in software) or full (Meta-World's scene as it is)")
    horizon: int = Field(500, ge=1, le=500, description="evaluation episode length in steps (Meta-World: 500)")
    benchmark_seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of MT1's 50 start positions per task: 0 "
                                "for reported results; tune any setting (BC steps, learning rate, feature layer) on "
                                "another seed, whose positions are all different, never on 0")
    bc: BCConfig = Field(default_factory=BCConfig, description="policy head and its training")
    device: str = Field("cpu", min_length=1, description="torch device of the frozen encoders")

    @field_validator("tasks", mode="before")
    @classmethod
    def _listed(cls, v):
        if isinstance(v, str):
            v = [t for t in v.split(",") if t]
        return v

    @model_validator(mode="after")
    def _held_out(self) -> MetaWorldConfig:
        if self.demos + self.episodes > POSITIONS:
            raise ValueError(f"demos ({self.demos}) + episodes ({self.episodes}) > {POSITIONS}: Meta-World makes "
                             f"{POSITIONS} start positions per task and evaluation positions must be held out")
        twice = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
        if twice:
            raise ValueError(f"task(s) {twice} listed more than once")
        return self


def wilson(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion."""
    from scipy.stats import binomtest

    ci = binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def score(successes: int, trials: int) -> dict:
    low, high = wilson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials, "ci_low": low, "ci_high": high}


def evaluate_metaworld(cfg: MetaWorldConfig, encoders: Sequence[str], out: Path, cache: Path,
                       progress: Progress | None = None) -> dict:
    """Evaluate every encoder spec on every task (see the module docstring); returns what OUT/metaworld.json holds.

    Every spec and task is checked before any work: ValueError / FileNotFoundError name the bad one;
    `RenderingUnavailable` says what is missing when frames cannot be rendered.
    """
    from mpi_data.eval.metaworld import import_metaworld

    out, cache = Path(out), Path(cache)
    if not encoders:
        raise EvalError("no encoder to evaluate: give state, pixels, random:RECIPE or a checkpoint")
    twice = sorted({e for e in encoders if list(encoders).count(e) > 1})
    if twice:
        raise EvalError(f"encoder(s) {twice} given more than once")
    import_metaworld()
    check_tasks(cfg.tasks)
    observers = [make_observer(spec, out / "encoders", cfg.device) for spec in encoders]
    result = {"config": cfg.model_dump(mode="json"), "metaworld": metaworld_version(), "confidence": CONFIDENCE,
              "demos": {}, "encoders": {o.name: {"tasks": {}, "cpu_s": 0.0, "wall_s": 0.0} for o in observers}}
    for task in cfg.tasks:
        world = TaskWorld(task, cfg.benchmark_seed, cfg.camera, cfg.image_size, cfg.quality)
        try:
            demos = _demos(world, cfg, cache, result, progress)
            for observer in observers if demos else []:  # no demonstration succeeded: nothing to clone
                _evaluate_task(world, demos, observer, cfg, result["encoders"][observer.name], progress)
        finally:
            world.close()
        _summarise(result)
        write_outputs(result, out)
    return result


def _demos(world: TaskWorld, cfg: MetaWorldConfig, cache: Path, result: dict, progress: Progress | None
           ) -> list[Demo]:
    cpu, wall = time.process_time(), time.perf_counter()
    phase = f"demos {world.task}"
    folder = cache_folder(cache, world.task, cfg.benchmark_seed, cfg.camera, cfg.image_size, cfg.quality)
    demos, recorded = load_demos(world, folder, range(cfg.demos),
                                 None if progress is None else lambda d, t: progress(phase, d, t))
    good = [d for d in demos if d.success]
    result["demos"][world.task] = {
        "positions": [0, cfg.demos - 1], "succeeded": len(good), "recorded": recorded,
        "cached": len(demos) - recorded, "failed_positions": [d.position for d in demos if not d.success],
        "mean_steps": float(np.mean([len(d.actions) for d in good])) if good else None,
        "cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall}
    return good


def _evaluate_task(world: TaskWorld, demos: list[Demo], observer: Observer, cfg: MetaWorldConfig, row: dict,
                   progress: Progress | None) -> None:
    cpu, wall = time.process_time(), time.perf_counter()
    phase = f"{observer.name} {world.task}"
    features = np.concatenate([observer.encode(d.frames if observer.frames else None, d.states) for d in demos])
    actions = np.concatenate([d.actions for d in demos])
    positions = range(POSITIONS - cfg.episodes, POSITIONS)
    per_seed, outcomes, steps = [], [], []
    for seed in range(cfg.seeds):
        policy = train_bc(features, actions, cfg.bc, seed)

        def act(frame: np.ndarray | None, state: np.ndarray) -> np.ndarray:
            frames = None if frame is None else frame[None]
            return policy.act(observer.encode(frames, state[None])[0])

        wins, won = 0, []
        for i, position in enumerate(positions):
            success, n = rollout(world, position, act, cfg.horizon, observer.frames)
            wins += success
            won.append(bool(success))
            steps.append(n)
            if progress is not None:
                progress(phase, seed * cfg.episodes + i + 1, cfg.seeds * cfg.episodes)
        per_seed.append(wins)
        outcomes.append(won)
    cpu_s, wall_s = time.process_time() - cpu, time.perf_counter() - wall
    row["tasks"][world.task] = {**score(sum(per_seed), cfg.seeds * cfg.episodes), "per_seed": per_seed,
                                "outcomes": outcomes, "positions": [positions[0], positions[-1]],
                                "mean_steps": float(np.mean(steps)),
                                "feature_dim": int(features.shape[1]), "train_pairs": int(len(features)),
                                "cpu_s": cpu_s, "wall_s": wall_s}
    row["cpu_s"] += cpu_s
    row["wall_s"] += wall_s


def _summarise(result: dict) -> None:
    for row in result["encoders"].values():
        tasks = row["tasks"].values()
        row["mean"] = score(sum(t["successes"] for t in tasks), sum(t["trials"] for t in tasks)) if tasks else None
    rows = list(result["encoders"].items())
    result["paired"] = [
        {"a": na, "b": nb, **paired_difference(*({t: v["outcomes"] for t, v in r["tasks"].items()} for r in (ra, rb)))}
        for i, (na, ra) in enumerate(rows) for nb, rb in rows[i + 1:] if set(ra["tasks"]) & set(rb["tasks"])]


def write_outputs(result: dict, out: Path) -> None:
    """OUT/metaworld.json, .md and .png from a result (see the module docstring)."""
    from mpi_data.eval.report import draw_success_chart, render_table

    out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out / JSON, (json.dumps(result, indent=1) + "\n").encode())  # encoders in the order given
    write_bytes_atomic(out / TABLE, render_table(result).encode())
    draw_success_chart(result, out / CHART)
