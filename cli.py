"""The `mpi-data` command line: parses arguments, calls the library, shows progress. No logic lives here."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

app = typer.Typer(
    help="Build validated, sharded keyframe-triplet datasets from Ego4D hand-object interactions, and train MPI.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True)


def _fail(message: str) -> None:
    console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(1)


@app.command()
def synth(
    root: Annotated[Path, typer.Argument(help="folder to write the synthetic Ego4D root into")],
    seed: Annotated[int, typer.Option(help="random seed: same seed, same data")] = 0,
    num_videos: Annotated[int, typer.Option(help="number of full-scale videos")] = 3,
    seconds: Annotated[float, typer.Option(help="length of each video in seconds")] = 60.0,
    width: Annotated[int, typer.Option(help="frame width in pixels")] = 640,
    height: Annotated[int, typer.Option(help="frame height in pixels")] = 480,
    gop: Annotated[int, typer.Option(help="keyframe interval of the H.264 encode, in frames")] = 120,
) -> None:
    """Write a synthetic Ego4D-format root (annotations, ego4d.json, clips, full-scale videos) with ground truth."""
    from mpi_data.synth import SynthConfig, generate

    try:
        cfg = SynthConfig(root=root, seed=seed, num_videos=num_videos, video_seconds=seconds, width=width,
                          height=height, gop=gop)
    except ValueError as e:
        _fail(str(e))
    with console.status(f"writing synthetic Ego4D root to {root}"):
        truth = generate(cfg)
    console.print(f"wrote {root} (ground truth: {truth})")


@app.command()
def ingest(
    root: Annotated[Path, typer.Argument(help="Ego4D root, as written by the Ego4D CLI")],
    out: Annotated[Path, typer.Argument(help="output folder of the build")],
    recipe: Annotated[Path | None, typer.Option(help="TOML recipe (see pipelines/); options below override it")] = None,
    annotations: Annotated[
        list[Path] | None,
        typer.Option("--annotations", help="annotation file to read (repeatable); default: detect under ROOT"),
    ] = None,
    videos: Annotated[
        Literal["clips", "full_scale"] | None,
        typer.Option(help="decode clips (clip_frame_number) or full-scale videos (frame_number) [default: clips]"),
    ] = None,
    val_fraction: Annotated[float | None, typer.Option(help="share of v2 videos in the val split [0.1]")] = None,
    keep_going: Annotated[
        bool | None, typer.Option(help="record malformed actions as schema_error rejects instead of stopping")
    ] = None,
    image_size: Annotated[int | None, typer.Option(help="output side, or short side with --crop full [224]")] = None,
    crop: Annotated[
        Literal["center", "full"] | None,
        typer.Option(help="center: crop the longer side to the shorter; full: keep the whole frame [center]"),
    ] = None,
    image_format: Annotated[Literal["jpeg", "png"] | None, typer.Option(help="stored image format [jpeg]")] = None,
    quality: Annotated[int | None, typer.Option(help="JPEG quality [95]")] = None,
    min_visible: Annotated[
        float | None, typer.Option(help="min visible fraction of a trans/final target box after the crop [0.5]")
    ] = None,
    formats: Annotated[str | None, typer.Option("--format", help="shard formats, comma separated [parquet,wds]")] = None,
    shard_samples: Annotated[int | None, typer.Option(help="at most this many samples per shard [1000]")] = None,
    shard_bytes: Annotated[int | None, typer.Option(help="at most about this many image bytes per shard")] = None,
    seed: Annotated[int | None, typer.Option(help="seed of the global sample order [0]")] = None,
    workers: Annotated[int | None, typer.Option(help="video decoding processes [number of cores]")] = None,
    manifest_only: Annotated[bool, typer.Option(help="read annotations only: manifest, rejects and index")] = False,
    overwrite: Annotated[bool, typer.Option(help="replace a build of another recipe in OUT")] = False,
) -> None:
    """Build OUT from an Ego4D root: every action accepted (frames, boxes, text in shards) or rejected with a reason.

    A killed build resumes when rerun; a finished one is left as it is.
    """
    from pydantic import ValidationError

    from mpi_data.ego4d.layout import AnnotationError
    from mpi_data.ingest import BuildExists
    from mpi_data.ingest import ingest as run_ingest
    from mpi_data.recipes import load_recipe

    overrides = {
        "ingest": {"videos": videos, "val_fraction": val_fraction, "keep_going": keep_going},
        "frames": {"image_size": image_size, "crop": crop, "image_format": image_format, "quality": quality,
                   "min_visible": min_visible},
        "shards": {"formats": formats.split(",") if formats else None, "shard_samples": shard_samples,
                   "shard_bytes": shard_bytes, "seed": seed},
    }
    try:
        cfg = load_recipe(recipe, root=root, annotations=annotations or [], overrides=overrides)
    except (ValidationError, ValueError, OSError) as e:
        _fail(f"recipe: {e}")
    with _Bars() as bars:
        try:
            result = run_ingest(cfg, out, manifest_only=manifest_only, workers=workers, overwrite=overwrite,
                                progress=bars.update)
        except (AnnotationError, FileNotFoundError, BuildExists) as e:
            _fail(str(e))
    for note in result.notes:
        console.print(f"[yellow]note:[/] {note}")
    if result.up_to_date:
        console.print(f"{out} is already built with this recipe: nothing to do")
    _print_summary(result)


class _Bars:
    """One rich progress bar per phase."""

    LABELS = {"annotations": "reading annotations", "frames": "decoding videos", "shards": "writing shards"}

    def __init__(self):
        self.progress = Progress(TextColumn("{task.description:<20}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), console=console, transient=False)
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def update(self, phase: str, done: int, total: int) -> None:
        if phase not in self.tasks:
            self.tasks[phase] = self.progress.add_task(self.LABELS.get(phase, phase), total=total)
        self.progress.update(self.tasks[phase], completed=done, total=total)


def _print_summary(result) -> None:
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
    ok = read == result.accepted + result.rejected
    mark = "[green]ok" if ok else "[red]BROKEN"
    console.print(f"actions read {read} = accepted {result.accepted} + rejected {result.rejected}: {mark}")


@app.command()
def validate(out: Annotated[Path, typer.Argument(help="a built output folder")]) -> None:
    """Check a build: index vs files (sha256, counts), schema, image sizes, boxes, unique ids, formats agree."""
    from mpi_data.shards.validate import CHECKS, MAX_LISTED
    from mpi_data.shards.validate import validate as run_validate

    with console.status(f"validating {out}"):
        report = run_validate(out)
    table = Table(title=f"validate {out}")
    table.add_column("check")
    table.add_column("items", justify="right")
    table.add_column("result")
    for check in CHECKS:
        errs = report.errors.get(check, [])
        table.add_row(check, str(report.checked.get(check, 0)), f"[red]{len(errs)} failed" if errs else "[green]ok")
    console.print(table)
    for check in CHECKS:
        for msg in report.errors.get(check, [])[:MAX_LISTED]:
            console.print(f"[red]{check}:[/] {msg}")
        extra = len(report.errors.get(check, [])) - MAX_LISTED
        if extra > 0:
            console.print(f"[red]{check}:[/] … and {extra} more")
    if not report.ok:
        raise typer.Exit(1)
    console.print(f"[green]{out} is valid")


@app.command()
def inspect(
    out: Annotated[Path, typer.Argument(help="a built output folder")],
    n: Annotated[int, typer.Option("--n", help="number of samples on the sheet")] = 16,
    sheet: Annotated[Path | None, typer.Option("--out", help="PNG to write [OUT/inspect.png]")] = None,
    split: Annotated[str | None, typer.Option(help="only samples of this split")] = None,
) -> None:
    """Draw a contact sheet of triplets (init | trans | final) with every box and the caption."""
    from mpi_data.report.inspect import inspect as run_inspect

    target = sheet or out / "inspect.png"
    try:
        count = run_inspect(out, target, n=n, split=split)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    console.print(f"wrote {target} ({count} samples)")


@app.command()
def schema(
    out: Annotated[Path, typer.Argument(help="folder to write the JSON Schema files into")] = Path("schemas"),
    check: Annotated[bool, typer.Option(help="compare with the files in OUT instead of writing; exit 1 on drift")] = False,
) -> None:
    """Export the JSON Schema of every public model (TripletRecord, Reject, configs, Ego4D inputs)."""
    from mpi_data.schemas import drifted, write_schemas

    if check:
        bad = drifted(out)
        if bad:
            _fail(f"schemas out of date: {', '.join(bad)}; regenerate with `mpi-data schema {out}`")
        console.print(f"schemas in {out} match the models")
        return
    for path in write_schemas(out):
        console.print(f"wrote {path}")


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
