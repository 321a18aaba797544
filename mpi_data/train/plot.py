"""The loss-curve picture of a run (`loss.png`), drawn with matplotlib's Agg backend (no display needed).

`draw_loss_curve(records, path, title)` plots every training loss term of the metrics records against the step as
solid lines and the validation losses (`val_loss`, `val_loss_pred`, ...) as dashed lines with markers in the same
colour, on a log-scaled loss axis; the learning rate is a grey line on a second, log-scaled axis at the right.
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
    handles = []
    for term in TERMS:
        steps, values = _series(records, term)
        if steps:
            handles += ax.plot(steps, values, color=COLOURS[term], linewidth=2 if term == "loss" else 1.2,
                               label=f"train {LABELS[term]}")
    for term in TERMS:
        steps, values = _series(records, f"val_{term}")
        if steps:
            handles += ax.plot(steps, values, color=COLOURS[term], linestyle="--", marker="o", markersize=4,
                               linewidth=1.2, label=f"val {term}")
    ax.set_ylabel("loss")
    if handles:
        ax.set_yscale("log")
        ax.set_ylabel("loss (log scale)")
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
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.73, 0.92), fontsize="small",
                   frameon=False, title="solid: train, dashed: val", title_fontsize="small", alignment="left")
    else:
        ax.text(0.5, 0.5, "no logged steps yet", transform=ax.transAxes, ha="center", va="center", color="grey")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    path = Path(path)
    write_bytes_atomic(path, buffer.getvalue())
    return path
