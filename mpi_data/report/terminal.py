"""What the command line prints: progress bars, and the summary tables of ingest, validate and autolabel.

Rendering only; every number comes from the stage's own result. Messages are text: brackets in them
("mpi-data[s3]", "[Errno 2]", a JSON path) are escaped before they reach rich.
"""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

# soft wrap: a long line stays one line in a log file, rather than being cut at 80 columns
console = Console(stderr=True, soft_wrap=True)

LABELS = {"videos": "encoding videos", "episodes": "recording episodes", "annotations": "reading annotations",
          "frames": "decoding videos",
          "shards": "writing shards", "upload": "uploading", "autolabel": "labelling samples", "train": "training"}


def error(message: str) -> None:
    """`error: <message>` on the console, with any URL's credentials hidden (`storage.redact`)."""
    from mpi_data.storage import redact

    console.print(f"[bold red]error:[/] {escape(redact(message))}", soft_wrap=True, markup=True, highlight=False)


class Bars:
    """One rich progress bar per phase; `update(phase, done, total)` is every stage's progress callback."""

    def __init__(self):
        self.progress = Progress(TextColumn("{task.description:<20}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), console=console, transient=False)
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        return self  # the display starts with the first bar, so an early error prints alone

    def __exit__(self, *exc):
        if self.tasks:
            self.progress.stop()

    def update(self, phase: str, done: int, total: int) -> None:
        if not self.tasks:
            self.progress.start()
        if phase not in self.tasks:
            self.tasks[phase] = self.progress.add_task(LABELS.get(phase, phase), total=total)
        self.progress.update(self.tasks[phase], completed=done, total=total)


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
