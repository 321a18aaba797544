"""The Meta-World result as a Markdown table and a bar chart (matplotlib, Agg canvas).

Table: one row per encoder, one column per task plus the pooled mean and the row's CPU time; a cell is the
success rate, its 95% Wilson interval and the counts. Chart (`success_figure`): per task (and the mean) one bar per
encoder with its rate printed on it and its interval as a whisker.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

from mpi_data.eval.config import POSITIONS
from mpi_data.io import write_bytes_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

MLP = "-> BatchNorm -> MLP with 2 hidden layers of 256 + ReLU -> action, MSE behaviour cloning with Adam"
PROPRIO = "proprioception (hand xyz, gripper)"
HEADS = {
    "aggregate": f"frozen encoder, ṽ of the current frame + {PROPRIO} {MLP}",
    "tokens": f"frozen encoder, the fused patch tokens (flattened) of the current frame + {PROPRIO} {MLP}",
    "pcmap": ("frozen encoder, its token sequence [fused patch tokens | ṽ] of the current frame pooled by a MAP "
              f"block whose query is a learned latent + the {PROPRIO} through a 2-layer MLP -> BatchNorm -> Linear -> "
              "action de-standardised by the demonstrations' mean and std (the official MPI evaluation's "
              f"PCAdaPolicy), MSE behaviour cloning with AdamW; the state and pixels rows: their observation {MLP}"),
}
"""The policy head of each `features` setting, for the protocol note."""
PROTOCOL = (
    "Protocol (the paper follows R3M's): {head} (lr 1e-3, batch 32) on scripted demonstrations; success = "
    "Meta-World's `success` at any step of an episode. "
    "Different from the paper: demonstrations from Meta-World v3's scripted policies instead of R3M's recorded "
    "ones, the {camera} camera at {size}x{size} ({quality} rendering) instead of R3M's three custom views, the "
    "last policy scored instead of the best of periodic evaluations, {steps} steps instead of 20000, the "
    "frame's features without frame stacking."
)
CHART_COLOURS = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
"""One per encoder in the order given (seaborn's "deep" palette), repeating after 8."""
DPI = 150


def _cell(s: dict | None) -> str:
    if s is None:
        return "–"
    return f"{s['rate']:.2f} [{s['ci_low']:.2f}, {s['ci_high']:.2f}] ({s['successes']}/{s['trials']})"


def _unstable(result: dict) -> list[str]:
    """The note on unstable simulations, per row and task, when there were any."""
    cells = [f"`{name}` on {task}: {t['unstable_episodes']} episode(s), {t['unstable_steps']} step(s)"
             for name, row in result["encoders"].items() for task, t in row["tasks"].items()
             if t.get("unstable_episodes")]
    if not cells:
        return []
    return ["Unstable simulations (MuJoCo found NaN, Inf or huge values and reset the simulation; the episode ran on "
            "and its outcome is kept): " + "; ".join(cells) + "."]


def render_table(result: dict) -> str:
    """The Markdown table of `evaluate_metaworld`'s result (tasks done so far)."""
    cfg = result["config"]
    tasks = list(result["demos"])
    head = ["encoder", *tasks, "mean", "CPU s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in result["encoders"].items():
        cells = [_cell(row["tasks"].get(t)) for t in tasks]
        lines.append("| " + " | ".join([f"`{name}`", *cells, _cell(row.get("mean")), f"{row['cpu_s']:.0f}"]) + " |")
    demos = ", ".join(f"{t} {d['succeeded']}/{d['succeeded'] + len(d['failed_positions'])} "
                      + (f"(mean {d['mean_steps']:.0f} steps)" if d["succeeded"] else "(not evaluated)")
                      for t, d in result["demos"].items())
    notes = [
        "",
        f"Budget: {cfg['demos']} demonstrations (start positions 0-{cfg['demos'] - 1}) per task; "
        f"{cfg['episodes']} episodes (held-out positions {POSITIONS - cfg['episodes']}-{POSITIONS - 1}) x "
        f"{cfg['seeds']} seed(s) per task and encoder, at most {cfg['horizon']} steps each; "
        f"Meta-World {result['metaworld']}, MT1 seed {cfg['benchmark_seed']}.",
        f"Cells: success rate [{result['confidence']:.0%} Wilson interval] (successes/episodes, seeds pooled); mean: "
        "all tasks pooled. CPU s: process CPU seconds of the row (features, training, rollouts with rendering); "
        "demonstrations are recorded once and shared by all rows.",
        f"Scripted demonstrations that succeeded: {demos}.",
        *_unstable(result),
        *(["The `conv` row has no pre-trained encoder: a ConvNet (4 convolutions of 32 channels, a 50-wide LayerNorm "
           "trunk, + proprioception, the MLP head) trained end to end on 64x64 frames with random shifts of up to 4 "
           "pixels, the from-scratch baseline of Hansen et al. 2023."] if "conv" in result["encoders"] else []),
        *(["Evaluation under unseen appearance (`--shift appearance`): every episode's frames get a look of its own "
           "(light intensity and directions, floor, table and wall colours, a distractor on the table), drawn per "
           "task and start position, the same for every row; the demonstrations are clean."]
          if cfg.get("shift", "none") == "appearance" else []),
        PROTOCOL.format(camera=cfg["camera"], size=cfg["image_size"], quality=cfg["quality"], steps=cfg["bc"]["steps"],
                        head=HEADS[cfg.get("features", "aggregate")]),
    ]
    paired = []
    if result.get("paired"):
        paired = ["", "## Paired differences", "", "| a − b | mean success difference [95 % CI] | p (clustered) | "
                  "episodes only a / only b won |", "|---|---|---|---|"]
        paired += [f"| `{p['a']}` − `{p['b']}` | {p['diff']:+.3f} [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] | "
                   f"{p['p_value']:.3g} | {p['a_only']} / {p['b_only']} |" for p in result["paired"]]
        paired.append("")
        paired.append("Same tasks, positions and BC seeds for every encoder, so rows differ episode by episode: the "
                      "difference is the mean over tasks, its interval a bootstrap that resamples whole seeds and "
                      "whole positions within each task; p is a sign-flip permutation test over (task, BC seed) "
                      "clusters, whose smallest value is 2 / 2^clusters.")
    return "\n".join(["# Meta-World success", "", *lines, *notes, *paired]) + "\n"


def success_figure(result: dict) -> Figure:
    """The success chart of `evaluate_metaworld`'s result as a matplotlib Figure (Agg canvas, no pyplot state).

    One group per task in the result's order plus the pooled mean (shaded), one bar per encoder in the order given,
    each bar's rate printed above its Wilson whisker. A rate of 0 gets a thick line over the baseline in its colour,
    so the bar is seen; a task none of whose demonstrations succeeded is marked "not evaluated", an encoder not
    scored on a task that others were scored on "n/a". Bars are a third of an inch wide or more whatever their
    number (the figure widens), so their labels stay horizontal.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names, tasks = list(result["encoders"]), list(result["demos"])
    groups = [*tasks, "mean"]
    n = max(1, len(names))
    bar = 0.8 / n
    cfg = result["config"]
    seeds = f"{cfg['seeds']} BC seed{'s' * (cfg['seeds'] != 1)}"
    title = (f"Meta-World success rate, {result['confidence']:.0%} Wilson intervals",
             f"{cfg['episodes']} held-out episodes × {seeds} per task and encoder, {cfg['demos']} demonstrations per "
             "task")
    # the legend goes below in up to 3 columns, fewer when its names (paths, often) are long; the figure is as wide
    # as the bars, the legend or the title need (a legend wider than the figure would leave the axes no room)
    bars_width = _BARS_LEFT + len(groups) * (0.42 * n + 0.5)
    columns = min(n, 3)
    while columns > 1 and _legend_width(names, columns) > bars_width:
        columns -= 1
    width = max(bars_width, _legend_width(names, columns) + 0.4, max(map(len, title)) * _CHAR_INCHES * 10 + 0.4)
    fig = Figure(figsize=(width, 4.8), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.axvspan(len(tasks) - 0.5, len(tasks) + 0.5, color="0.93", zorder=0)
    for i, name in enumerate(names):
        row, colour = result["encoders"][name], CHART_COLOURS[i % len(CHART_COLOURS)]
        label = name   # on the encoder's first bar only: one legend entry each
        for g, group in enumerate(groups):
            s = row.get("mean") if group == "mean" else row["tasks"].get(group)
            x = g - 0.4 + bar * (i + 0.5)
            if s is None:   # not scored (yet) for this encoder: said so, not left to look like a rate of 0
                if group != "mean" and any(group in other["tasks"] for other in result["encoders"].values()):
                    ax.text(x, 0.02, "n/a", ha="center", va="bottom", fontsize=7, color="0.4", rotation=90)
                continue
            ax.bar(x, s["rate"], bar * 0.92, color=colour, label=label, zorder=2)
            label = None
            if s["rate"] == 0:   # a bar of height 0: a thick line in its colour over the baseline
                ax.hlines(0, x - bar * 0.46, x + bar * 0.46, colors=colour, linewidth=5, clip_on=False, zorder=3)
            ax.errorbar(x, s["rate"], yerr=[[s["rate"] - s["ci_low"]], [s["ci_high"] - s["rate"]]], fmt="none",
                        ecolor="black", elinewidth=1, capsize=min(4.0, 40 * bar), zorder=4)
            ax.text(x, s["ci_high"] + 0.015, f"{s['rate']:.2f}", ha="center", va="bottom", fontsize=7, zorder=5)
    for g, task in enumerate(tasks):
        if result["demos"][task]["succeeded"] == 0:
            ax.text(g, 0.5, "not evaluated", ha="center", va="center", rotation=90, fontsize=8, color="0.4")
    ax.set_xticks(range(len(groups)), [group.removesuffix("-v3") for group in tasks] + ["mean (pooled)"])
    ax.set_xlim(-0.5, len(groups) - 0.5)
    ax.set_ylim(0, 1.18)
    ax.set_yticks([0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax.grid(axis="y", color="0.85", zorder=1)
    ax.set_axisbelow(True)
    ax.set_xlabel("Meta-World task (v3)")
    ax.set_ylabel("success rate")
    ax.set_title("\n".join(title), fontsize=10)
    if ax.get_legend_handles_labels()[0]:   # none before the first task is scored (the chart is drawn as tasks end)
        fig.legend(title="encoder", loc="outside lower center", ncols=columns, fontsize=8, title_fontsize=8,
                   frameon=False)
    return fig


_BARS_LEFT = 1.6
"""Inches the figure needs besides its bars (axis label, ticks, margins)."""
_CHAR_INCHES = 0.0085
"""About the width of one character of DejaVu Sans, in inches per point of font size."""


def _legend_width(names: list[str], columns: int) -> float:
    """About how many inches a fontsize-8 legend of `names` in `columns` columns takes (swatch + text per column)."""
    rows = [names[i::columns] for i in range(columns)]   # matplotlib fills the columns in turn
    return sum(0.45 + 8 * _CHAR_INCHES * max(len(name) for name in column) for column in rows if column)


def draw_success_chart(result: dict, path: Path) -> Path:
    """`success_figure(result)` as a PNG at `path` (written atomically)."""
    buf = io.BytesIO()
    success_figure(result).savefig(buf, format="png")
    write_bytes_atomic(path, buf.getvalue())
    return path


def scale_figure(curve: dict) -> Figure:
    """The data-scale curve of `benchmarks/downstream.py --scale` as a matplotlib Figure: shifted success (with its
    Wilson interval) against the pre-training world's size (log scale), one line per step regime (steps fixed, or
    scaled with the data), and random init as a band (its interval) with its rate as a dashed line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ref = curve["random_init"]["success"]
    ax.axhspan(ref["ci_low"], ref["ci_high"], color="0.9", zorder=0)
    ax.axhline(ref["rate"], color="0.4", linestyle="--", linewidth=1, label="random init", zorder=1)
    for i, regime in enumerate(("equal", "scaled")):
        points = sorted((p for p in curve["points"] if p["regime"] == regime), key=lambda p: p["episodes"])
        if not points:
            continue
        x = [p["episodes"] * (1.03 if i else 0.97) for p in points]   # side by side where both regimes meet
        rate = [p["success"]["rate"] for p in points]
        err = [[r - p["success"]["ci_low"] for r, p in zip(rate, points)],
               [p["success"]["ci_high"] - r for r, p in zip(rate, points)]]
        label = "steps fixed" if regime == "equal" else "steps scaled with the data"
        ax.errorbar(x, rate, yerr=err, marker="o", capsize=4, color=CHART_COLOURS[i], label=label, zorder=2)
    sizes = sorted({p["episodes"] for p in curve["points"]})
    ax.set_xscale("log")
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.minorticks_off()
    ax.set_ylim(0, 1)
    ax.grid(axis="y", color="0.85")
    cfg = curve["config"]
    ax.set_xlabel("pre-training world: episodes per task")
    ax.set_ylabel("success rate, shifted looks")
    ax.set_title(f"Meta-World success under unseen looks (pcmap)\n{cfg['episodes']} episodes x {cfg['seeds']} BC "
                 f"seed(s) per task, 95 % Wilson intervals", fontsize=9)  # two lines: one is wider than the figure
    ax.legend(fontsize=8, frameon=False)
    return fig


def draw_scale_chart(curve: dict, path: Path) -> Path:
    """`scale_figure(curve)` as a PNG at `path` (written atomically)."""
    buf = io.BytesIO()
    scale_figure(curve).savefig(buf, format="png")
    write_bytes_atomic(path, buf.getvalue())
    return path
