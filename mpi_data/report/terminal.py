"""What the command line prints: progress bars, and the summary tables of ingest, validate and autolabel.

Rendering only; every number comes from the stage's own result. Progress is a rich bar on a terminal and a plain
line every few seconds otherwise (`Bars`), so a log file shows how far a stage got while it runs. Messages are
text: brackets in them ("mpi-data[s3]", "[Errno 2]", a JSON path) are escaped before they reach rich.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

# soft wrap: a long line stays one line in a log file, rather than being cut at 80 columns
console = Console(stderr=True, soft_wrap=True)

LABELS = {"plan": "planning videos", "annotation files": "writing annotations", "videos": "encoding videos",
          "episodes": "recording episodes", "annotations": "reading annotations", "frames": "decoding videos",
          "shards": "writing shards", "upload": "uploading", "autolabel": "labelling samples", "train": "training",
          "coco": "writing COCO files", "fiftyone": "adding samples", "rejects": "reading rejects"}


def error(message: str) -> None:
    """`error: <message>` on the console, with any URL's credentials hidden (`storage.redact`)."""
    from mpi_data.storage import redact

    console.print(f"[bold red]error:[/] {escape(redact(message))}", soft_wrap=True, markup=True, highlight=False)


PROGRESS_EVERY = 10.0
"""Seconds between the plain progress lines of a phase when the console is not a terminal (`mpi-data
--progress-every`, or MPI_DATA_PROGRESS_EVERY); 0: a line on every update."""

METRIC_NAMES = {"samples_per_s": "samples/s", "corrupt_skipped": "corrupt skipped"}
HIDDEN = ("step", "epoch")


def format_number(value: float, digits: int = 4) -> str:
    """`value` with `digits` significant digits: 1.25e-05, 0.3127, 812.4, 12."""
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _metric_order(key: str) -> int:
    return 0 if key == "loss" else 1 if key.startswith("loss") else 2 if key.startswith("val_") else \
        3 if key == "lr" else 4 if key == "samples_per_s" else 5


def format_metrics(metrics: dict) -> str:
    """`loss 1.234 loss_pred 0.4567 val_loss 1.301 lr 0.00125 samples/s 812.4`: the training losses, the validation
    losses, lr (3 significant digits), throughput, anything else; numbers with 4 significant digits."""
    keys = sorted((k for k, v in metrics.items() if k not in HIDDEN and isinstance(v, (int, float))),
                  key=_metric_order)
    return " ".join(f"{METRIC_NAMES.get(k, k)} {format_number(metrics[k], 3 if k == 'lr' else 4)}" for k in keys)


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class _Phase:
    """What a plain progress line of one phase needs: when and where it started, and what was printed last."""

    def __init__(self, done: int, now: float):
        self.start, self.start_done = now, done
        self.printed_at: float | None = None
        self.printed: tuple | None = None
        self.state: tuple = (done, 0)
        self.metrics: dict = {}

    def line(self, label: str, now: float) -> str:
        done, total = self.state
        pct = f" ({100 * done / total:.0f}%)" if total else ""
        text = f"{label} {done}/{total}{pct}"
        if self.metrics:
            text += " " + format_metrics(self.metrics)
        elapsed = now - self.start
        text += f" elapsed {_clock(elapsed)}"
        moved = done - self.start_done
        if total and moved > 0 and done < total:
            text += f" ETA {_clock(elapsed / moved * (total - done))}"
        return text


class Bars:
    """Every stage's progress callback: `update(phase, done, total, metrics=None)`.

    On a terminal, one rich progress bar per phase (with the latest `metrics`, e.g. train's loss and samples/s).
    Otherwise (output sent to a file or a pipe) a plain line per phase at its first update, then at most every
    `every` seconds (default `PROGRESS_EVERY`), and at its end: done/total, the latest metrics, elapsed time and ETA.
    While a phase waits for its next update (an evaluation job taking minutes), a background thread repeats its
    line every `every` seconds, so the log shows the stage is alive.
    """

    def __init__(self, every: float | None = None, clock: Callable[[], float] = time.monotonic):
        self.every, self.clock = (PROGRESS_EVERY if every is None else every), clock
        self.plain = not console.is_terminal
        self.progress = Progress(TextColumn("{task.description:<20}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=console,
                                 transient=False)
        self.tasks: dict[str, int] = {}
        self.phases: dict[str, _Phase] = {}
        self.metrics: dict[str, dict] = {}
        self.current: str | None = None  # the phase updated last: the one the heartbeat repeats
        self.lock = threading.Lock()
        self.stopped = threading.Event()
        self.heartbeat: threading.Thread | None = None

    def __enter__(self):
        return self  # the display starts with the first bar, so an early error prints alone

    def __exit__(self, *exc):
        if self.plain:
            self.stopped.set()
            if self.heartbeat is not None:
                self.heartbeat.join()
            now = self.clock()
            for phase, state in self.phases.items():
                if state.printed != state.state:  # the last state, unless it was just printed
                    self._print(phase, state, now)
        elif self.tasks:
            self.progress.stop()

    def update(self, phase: str, done: int, total: int, metrics: dict | None = None) -> None:
        if self.plain:
            with self.lock:
                self._plain(phase, done, total, metrics)
            return
        if not self.tasks:
            self.progress.start()
        latest = self.metrics.setdefault(phase, {})
        latest.update(metrics or {})  # a loss logged every few steps stays on the bar in between
        info = format_metrics(latest)
        if phase not in self.tasks:
            self.tasks[phase] = self.progress.add_task(LABELS.get(phase, phase), total=total, info=info)
        self.progress.update(self.tasks[phase], completed=done, total=total, info=info)

    def _plain(self, phase: str, done: int, total: int, metrics: dict | None) -> None:
        now = self.clock()
        state = self.phases.get(phase)
        if state is None:
            state = self.phases[phase] = _Phase(done, now)
        state.state = (done, total)
        self.current = phase
        if metrics:
            state.metrics.update(metrics)
        due = state.printed_at is None or now - state.printed_at >= self.every or (total and done >= total)
        if due and state.printed != state.state:
            self._print(phase, state, now)
        if self.heartbeat is None and self.every > 0:
            self.heartbeat = threading.Thread(target=self._beat, name="progress-lines", daemon=True)
            self.heartbeat.start()

    def _beat(self) -> None:
        while not self.stopped.wait(self.every):
            with self.lock:
                state = self.phases[self.current]
                done, total = state.state
                now = self.clock()
                if not (total and done >= total) and now - state.printed_at >= self.every:
                    self._print(self.current, state, now)

    def _print(self, phase: str, state: _Phase, now: float) -> None:
        console.print(state.line(LABELS.get(phase, phase), now), markup=False, highlight=False, soft_wrap=True)
        state.printed_at, state.printed = now, state.state


class _ConsoleHandler(logging.Handler):
    """Log records as console lines (above any progress bar): the message, warnings prefixed `warning:`."""

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        prefix = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        console.print(prefix + message, markup=False, highlight=False, soft_wrap=True)


@contextmanager
def log_to_console(name: str, level: int = logging.INFO) -> Iterator[None]:
    """Show the records of logger `name` (and its children) at `level` and above on the console while inside."""
    log = logging.getLogger(name)
    handler, previous = _ConsoleHandler(level), log.level
    log.addHandler(handler)
    log.setLevel(level)
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(previous)


def ingest_summary(result) -> None:
    """Accepted and rejected counts by reason, the shards, and the accounting identity of an `IngestResult`."""
    read = result.annotations.items_read
    table = Table(title=f"ingest → {result.out}", show_lines=False)
    table.add_column("outcome")
    table.add_column("count", justify="right")
    table.add_row("[green]accepted", str(result.accepted))
    for reason, n in sorted(result.rejected_by_reason.items()):
        table.add_row(f"[red]rejected: {reason}", str(n))
    table.add_row("[bold]actions read", f"[bold]{read}")
    console.print(table)
    if result.selection:
        sel = result.selection
        console.print(f"selection: {sel['chosen']} of {sel['available']} {sel['unit']}s in the annotations (the "
                      "actions of the others are not read)")
    for line in result.download:
        console.print(line, soft_wrap=True, highlight=False)
    for name, n in sorted(result.annotations.warnings.items()):
        console.print(f"[yellow]warning:[/] {name}: {n} (see the records' notes)")
    for s in result.shards:
        console.print(f"  {s.file}: {s.samples} samples, {s.bytes / 1e6:.1f} MB")
    if result.shards and "val" not in result.by_split:
        console.print("[yellow]warning:[/] no val split: every accepted sample is in train (splits are drawn by "
                      "video, and no video fell in val); `probe` will score on held-out train samples. Raise "
                      "--val-fraction to get one.")
    ann = result.annotations
    ann_rejected = sum(ann.rejected.values())
    if result.candidates in (None, ann.accepted):
        ok = read == result.accepted + result.rejected
        console.print(f"actions read {read} = accepted {result.accepted} + rejected {result.rejected}: "
                      f"{'[green]ok' if ok else '[red]BROKEN'}")
        return
    frame_rejected = result.rejected - ann_rejected
    ok = read == ann.accepted + ann_rejected and result.candidates == result.accepted + frame_rejected
    console.print(f"actions read {read} = accepted {ann.accepted} + rejected {ann_rejected} by the annotations; "
                  f"{result.candidates} samples asked for = accepted {result.accepted} + rejected {frame_rejected} "
                  f"by the frame stage: {'[green]ok' if ok else '[red]BROKEN'}")


def validate_summary(out: str, report) -> None:
    """One row per check of a `validate` report, then its first errors per check."""
    from mpi_data.shards.validate import CHECKS, MAX_LISTED
    from mpi_data.storage import redact

    out = redact(str(out))
    table = Table(title=f"validate {escape(out)}")
    table.add_column("check")
    table.add_column("items", justify="right")
    table.add_column("result")
    for check in CHECKS:
        errs = report.errors.get(check, [])
        result = (f"[red]{len(errs)} failed" if errs else
                  f"[yellow]not run: {report.not_run[check]}" if check in report.not_run else "[green]ok")
        table.add_row(check, str(report.checked.get(check, 0)), result)
    console.print(table)
    for check in CHECKS:
        for msg in report.errors.get(check, [])[:MAX_LISTED]:
            console.print(f"[red]{check}:[/] {escape(redact(msg))}")
        extra = len(report.errors.get(check, [])) - MAX_LISTED
        if extra > 0:
            console.print(f"[red]{check}:[/] … and {extra} more")
    if report.ok:
        console.print(f"[green]{out} is valid")


def autolabel_summary(out: str, result) -> None:
    """Captions by source and failures by reason of an `AutolabelResult`, and what the cache saved."""
    if result.up_to_date:
        console.print(f"{out} is already labelled with this configuration: nothing to do")
    table = Table(title=f"autolabel → {out}")
    table.add_column("captions by source")
    table.add_column("count", justify="right")
    for source, n in sorted(result.captions_by_source.items()):
        table.add_row(str(source), str(n))
    for reason, n in sorted(result.failures_by_reason.items()):
        table.add_row(f"[red]failed: {reason}", str(n))
    console.print(table)
    console.print(f"model answers computed {result.computed}, reused from the cache {result.cached}; "
                  f"boxes written {result.boxes_written}")


def coco_summary(result) -> None:
    """The COCO files of a `CocoResult`: images and boxes per split and role, and the time it took."""
    table = Table(title=f"COCO → {result.dest}")
    for column in ("file", "images", "annotations"):
        table.add_column(column, justify="left" if column == "file" else "right")
    for name, n in result.files.items():
        table.add_row(f"{name}/labels.json", str(n["images"]), str(n["annotations"]))
    console.print(table)
    console.print(f"exported {result.samples} samples in {result.seconds:.1f} s", highlight=False)


def export_summary(result) -> None:
    """A `FiftyOneResult`: what the dataset holds, which rejects carry no frames and why, and the rate and memory
    of the export (the closing note)."""
    if result.up_to_date:
        console.print(f"FiftyOne dataset {result.name!r} is already this export of the build: nothing to do",
                      markup=False, highlight=False)
        return
    for note in result.notes:
        console.print(f"[yellow]note:[/] {escape(note)}")
    r = result.rejects
    console.print(f"FiftyOne dataset {result.name!r}: {result.groups} samples (groups of init, trans, final) and "
                  f"{result.rejected_groups} of the {r.total} rejects with their frames, tagged 'rejected'; images "
                  f"in {result.media}", markup=False, highlight=False)
    if r.without:
        console.print(f"{sum(r.without.values())} of the {r.total} rejects carry no frames:", highlight=False)
        by_why: dict[str, dict[str, int]] = {}
        for (reason, why), n in sorted(r.without.items()):
            by_why.setdefault(why, {})[reason] = n
        for why, reasons in by_why.items():
            counts = ", ".join(f"{reason} {n}" for reason, n in reasons.items())
            console.print(f"  {sum(reasons.values())} ({counts}): {why}", markup=False, highlight=False)
    console.print(f"exported in {result.seconds:.1f} s ({result.start_seconds:.1f} s to start FiftyOne and its "
                  f"database), {result.rate:.0f} samples/s once started; peak memory (RSS) of this process "
                  f"{result.peak_rss_mb:.0f} MB", highlight=False)


def held_out_line(held) -> str:
    """Each pre-training loss on a held-out split beside what a model that learnt nothing would score, one line."""
    parts = []
    if held.loss_pred is not None:
        losses = held.pred_baselines["losses"]
        a, b = held.pred_baselines["blend"]
        parts.append(f"L_pred {held.loss_pred:.3f}; best trivial predictor {held.trivial_pred_name} "
                     f"{held.trivial_pred:.3f} ({held.loss_pred / held.trivial_pred:.2f}x; zero {losses['zero']:.3f}, "
                     f"init {losses['init']:.3f}, seen {losses['seen']:.3f}, average {losses['average']:.3f}, "
                     f"blend {a:.3f}·init + {b:.3f}·seen {losses['blend']:.3f})")
    if held.loss_det is not None:
        parts.append(f"L_det {held.loss_det:.3f}; best constant box {held.constant_box_det:.3f} "
                     f"({held.loss_det / held.constant_box_det:.2f}x)")
    if held.loss_con is not None:
        parts.append(f"L_con {held.loss_con:.3f}; chance ln {held.batch_size} {held.chance_con:.3f} "
                     f"({held.loss_con / held.chance_con:.2f}x)")
    return f"held-out losses ({held.split}, {held.n} samples): " + "; ".join(parts)


def held_out_summary(held) -> None:
    console.print(held_out_line(held), markup=False, highlight=False)


def probe_summary(r) -> None:
    """The probe's scores beside the mean-box baseline, and a loud warning when it scored train samples."""
    console.print(f"probe ({r.val_source}, {r.n_train} train / {r.n_val} scored): mean IoU {r.mean_iou:.3f}, "
                  f"AP@0.5 {r.ap50:.3f}; mean-box baseline: mean IoU {r.baseline_mean_iou:.3f}, "
                  f"AP@0.5 {r.baseline_ap50:.3f}")
    console.print(r.reading())
    if r.val_source != "val":
        console.print(f"[yellow]warning:[/] this build has no val split: the probe scored {r.n_val} train samples "
                      f"({r.val_source}), which the encoder saw in pre-training, so the score flatters it. Rebuild "
                      "with a larger --val-fraction for a held-out score.")
