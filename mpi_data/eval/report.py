"""The Meta-World result as a Markdown table and a bar chart (drawn with OpenCV, as the loss curve is).

Table: one row per encoder, one column per task plus the pooled mean and the row's CPU time; a cell is the
success rate, its 95% Wilson interval and the counts. Chart: per task (and the mean) one bar per encoder with its
interval as a whisker.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpi_data.eval.metaworld import POSITIONS
from mpi_data.io import write_bytes_atomic

PROTOCOL = (
    "Protocol (the paper follows R3M's): frozen encoder, ṽ of the current frame + proprioception (hand xyz, "
    "gripper) -> BatchNorm -> MLP with 2 hidden layers of 256 + ReLU -> action, MSE behaviour cloning with Adam "
    "(lr 1e-3, batch 32) on scripted demonstrations; success = Meta-World's `success` at any step of an episode. "
    "Different from the paper: demonstrations from Meta-World v3's scripted policies instead of R3M's recorded "
    "ones, the {camera} camera at {size}x{size} ({quality} rendering) instead of R3M's three custom views, the "
    "last policy scored instead of the best of periodic evaluations, {steps} Adam steps instead of 20000, the "
    "frame's features without frame stacking."
)
COLOURS = [(60, 60, 60), (150, 150, 150), (200, 120, 30), (40, 150, 40), (40, 40, 210), (170, 60, 170),
           (30, 170, 200), (120, 80, 40)]
"""BGR, one per encoder in the order given."""
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _cell(s: dict | None) -> str:
    if s is None:
        return "–"
    return f"{s['rate']:.2f} [{s['ci_low']:.2f}, {s['ci_high']:.2f}] ({s['successes']}/{s['trials']})"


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
        PROTOCOL.format(camera=cfg["camera"], size=cfg["image_size"], quality=cfg["quality"], steps=cfg["bc"]["steps"]),
    ]
    paired = []
    if result.get("paired"):
        paired = ["", "## Paired differences", "", "| a − b | mean success difference [95 % CI] | McNemar p | "
                  "episodes only a / only b won |", "|---|---|---|---|"]
        paired += [f"| `{p['a']}` − `{p['b']}` | {p['diff']:+.3f} [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] | "
                   f"{p['p_mcnemar']:.3g} | {p['a_only']} / {p['b_only']} |" for p in result["paired"]]
        paired.append("")
        paired.append("Same tasks, positions and BC seeds for every encoder, so rows differ episode by episode: the "
                      "difference is the mean over tasks, its interval a bootstrap that resamples whole seeds and "
                      "whole positions within each task; McNemar's exact test counts the discordant episodes.")
    return "\n".join(["# Meta-World success", "", *lines, *notes, *paired]) + "\n"


def draw_success_chart(result: dict, path: Path) -> Path:
    """Grouped bars of success rate with Wilson whiskers, one group per task plus the mean; a PNG at `path`."""
    names = list(result["encoders"])
    groups = list(result["demos"]) + ["mean"]
    left, right, y0, y1 = 60, 20, 40, 300
    labels = [group.removesuffix("-v3") for group in groups]
    group_w = max(60, 18 * len(names) + 20, *(cv2.getTextSize(label, FONT, 0.4, 1)[0][0] + 12 for label in labels))
    legend_w = max(cv2.getTextSize(name, FONT, 0.45, 1)[0][0] for name in names) + 22
    width = left + right + max(group_w * len(groups), legend_w)
    height = y1 + 40 + 22 * len(names)
    img = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(img, "Meta-World success rate", (left, 25), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for tick in np.linspace(0, 1, 6):
        y = int(round(y1 - tick * (y1 - y0)))
        cv2.line(img, (left, y), (left + group_w * len(groups), y), (225, 225, 225), 1)
        cv2.putText(img, f"{tick:.1f}", (20, y + 5), FONT, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    bar_w = (group_w - 20) // max(1, len(names))
    for g, group in enumerate(groups):
        gx = left + g * group_w + 10
        for i, name in enumerate(names):
            row = result["encoders"][name]
            s = row.get("mean") if group == "mean" else row["tasks"].get(group)
            if s is None:
                continue
            x = gx + i * bar_w
            colour = COLOURS[i % len(COLOURS)]
            top_y = int(round(y1 - s["rate"] * (y1 - y0)))
            cv2.rectangle(img, (x + 1, top_y), (x + bar_w - 2, y1), colour, -1)
            lo, hi = (int(round(y1 - s[k] * (y1 - y0))) for k in ("ci_low", "ci_high"))
            mid = x + bar_w // 2
            cv2.line(img, (mid, lo), (mid, hi), (0, 0, 0), 1, cv2.LINE_AA)
            for y in (lo, hi):
                cv2.line(img, (mid - 3, y), (mid + 3, y), (0, 0, 0), 1, cv2.LINE_AA)
        label = labels[g]
        (tw, _), _ = cv2.getTextSize(label, FONT, 0.4, 1)
        cv2.putText(img, label, (left + g * group_w + (group_w - tw) // 2, y1 + 18), FONT, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    x1 = left + group_w * len(groups)
    cv2.rectangle(img, (left, y0), (x1, y1), (0, 0, 0), 1)
    for i, name in enumerate(names):
        y = y1 + 45 + 22 * i
        cv2.rectangle(img, (left, y - 10), (left + 14, y + 2), COLOURS[i % len(COLOURS)], -1)
        cv2.putText(img, name, (left + 22, y), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding of the success chart failed")
    write_bytes_atomic(path, data.tobytes())
    return path
