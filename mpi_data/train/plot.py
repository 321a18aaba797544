"""The loss-curve picture of a run (`loss.png`), drawn with matplotlib's Agg backend (no display needed).

`draw_loss_curve(records, path, title)` plots every training loss term of the metrics records against the step as
solid lines and the validation losses (`val_loss`, `val_loss_pred`, ...) as dashed lines in the same colour (with
markers while there are few), on a log-scaled loss axis; the learning rate is a grey line on a second, log-scaled
axis at the right. A long run's per-step losses are noisy: past `SMOOTH_FROM` points each training term is drawn
faint as logged with its running mean over a window of about 2 % of the points on top, and the loss axis spans
the running means and validation losses, so a single spike does not squash the curves.
The PNG is written atomically. A `Figure` is made directly (not through pyplot), so nothing stays open between
calls and the function is cheap enough to run at every checkpoint.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

from mpi_data.io import write_bytes_atomic

TERMS = ("loss", "loss_pred", "loss_det", "loss_con")
COLOURS = {"loss": "black", "loss_pred": "tab:blue", "loss_det": "tab:green", "loss_con": "tab:red"}
LABELS = {"loss": "loss (total)", "loss_pred": "loss_pred (frame prediction)",
          "loss_det": "loss_det (box detection)", "loss_con": "loss_con (contrastive)"}
SIZE, DPI = (9.0, 5.4), 100  # 900 x 540 pixels
SMOOTH_FROM = 100  # logged points of a term past which it is drawn smoothed
MARKERS_UP_TO = 30  # validation points up to which each one gets a marker


def _running_mean(values: list[float], window: int) -> list[float]:
    """Mean of the last `window` values at each point (fewer at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def _series(records: Sequence[dict], key: str) -> tuple[list[float], list[float]]:
    points = [(r["step"], r[key]) for r in records if isinstance(r.get(key), (int, float)) and r[key] > 0]
    return [s for s, _ in points], [v for _, v in points]


def _log_ticks(axis) -> None:
    """Log-axis labels as plain numbers (0.5, 2, 0.001) rather than powers of ten; minor ticks are labelled only
    where the axis spans at most two decades (all of them under 0.6 decades, else 2 and 5), so labels
    never pile up."""
    from matplotlib.ticker import FuncFormatter

    def minor(value: float, _pos) -> str:
        lo, hi = sorted(axis.get_view_interval())
        decades = math.log10(hi / lo) if lo > 0 else math.inf
        mantissa = round(value / 10 ** math.floor(math.log10(value) + 1e-9))
        if decades > 2 or (decades > 0.6 and mantissa not in (2, 5)):
            return ""
        return f"{value:.3g}"

    axis.set_major_formatter(FuncFormatter(lambda value, _pos: f"{value:.3g}"))
    axis.set_minor_formatter(FuncFormatter(minor))


def draw_loss_curve(records: Sequence[dict], path: Path, title: str = "training loss") -> Path:
    """Plot the loss terms, validation losses and lr of `records` (metrics.jsonl dicts) to the PNG `path`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=SIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.09, right=0.64, top=0.92, bottom=0.11)  # the legend sits right of the lr axis
    ax = fig.add_subplot()
    ax.set_title(f"{title}: losses and learning rate")
    ax.set_xlabel("optimiser step")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(True, which="major", alpha=0.3)
    handles, shown = [], []
    smoothed = False
    for term in TERMS:
        steps, values = _series(records, term)
        if not steps:
            continue
        width = 2 if term == "loss" else 1.2
        label = f"train {LABELS[term]}"
        if len(steps) > SMOOTH_FROM:
            smoothed = True
            ax.plot(steps, values, color=COLOURS[term], linewidth=0.6, alpha=0.25)
            values = _running_mean(values, max(2, len(values) // 50))
        handles += ax.plot(steps, values, color=COLOURS[term], linewidth=width, label=label)
        shown += values
    for term in TERMS:
        steps, values = _series(records, f"val_{term}")
        if steps:
            marker = "o" if len(steps) <= MARKERS_UP_TO else None
            handles += ax.plot(steps, values, color=COLOURS[term], linestyle="--", marker=marker, markersize=4,
                               linewidth=1.6, label=f"val {term}")
            shown += values
    ax.set_ylabel("loss")
    if handles:
        ax.set_yscale("log")
        ax.set_ylabel("loss (log scale)")
        ax.set_ylim(min(shown) / 1.3, max(shown) * 1.3)
        _log_ticks(ax.yaxis)
    steps, lrs = _series(records, "lr")
    if steps:
        lr_ax = ax.twinx()
        handles += lr_ax.plot(steps, lrs, color="grey", linewidth=1, alpha=0.8, label="learning rate (right axis)")
        log_lr = max(lrs) / min(lrs) > 10
        if log_lr:
            lr_ax.set_yscale("log")
            _log_ticks(lr_ax.yaxis)
        lr_ax.set_ylabel("learning rate" + (" (log scale)" if log_lr else ""), color="dimgrey")
        lr_ax.tick_params(axis="y", which="both", colors="dimgrey")
    if handles:
        key = "solid: train" + (" (running mean; faint: as logged)" if smoothed else "") + ", dashed: val"
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.73, 0.92), fontsize="small",
                   frameon=False, title=key.replace("; ", ";\n"), title_fontsize="small", alignment="left")
    else:
        ax.text(0.5, 0.5, "no logged steps yet", transform=ax.transAxes, ha="center", va="center", color="grey")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    path = Path(path)
    write_bytes_atomic(path, buffer.getvalue())
    return path
