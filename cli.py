"""The `mpi-data` command line: parses arguments, calls the library, shows progress. No logic lives here."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn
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
    annotations: Annotated[
        list[Path] | None,
        typer.Option("--annotations", help="annotation file to read (repeatable); default: detect under ROOT"),
    ] = None,
    videos: Annotated[
        Literal["clips", "full_scale"], typer.Option(help="decode clips (clip_frame_number) or full-scale videos")
    ] = "clips",
    val_fraction: Annotated[float, typer.Option(help="share of v2 videos in the val split")] = 0.1,
    keep_going: Annotated[
        bool, typer.Option(help="record malformed actions as schema_error rejects instead of stopping")
    ] = False,
    manifest_only: Annotated[bool, typer.Option(help="read annotations only: manifest, rejects and index")] = False,
) -> None:
    """Read Ego4D FHO annotations into OUT/manifest.parquet and OUT/rejects.parquet, accounting for every action."""
    from mpi_data.ego4d.layout import AnnotationError
    from mpi_data.ingest import ingest as run_ingest
    from mpi_data.records import IngestConfig

    if not manifest_only:
        _fail("frame extraction is not available yet: run with --manifest-only")
    try:
        cfg = IngestConfig(root=root, annotations=annotations or [], videos=videos, val_fraction=val_fraction,
                           keep_going=keep_going)
    except ValueError as e:
        _fail(str(e))
    progress = Progress(TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TimeRemainingColumn(),
                        console=console, transient=True)
    tasks: dict[str, int] = {}

    def on_progress(file: str, done: int, total: int) -> None:
        if file not in tasks:
            tasks[file] = progress.add_task(f"reading {Path(file).name}", total=total)
        progress.update(tasks[file], completed=done)

    try:
        with progress:
            result = run_ingest(cfg, out, progress=on_progress)
    except (AnnotationError, FileNotFoundError) as e:
        _fail(str(e))
    for note in result.notes:
        console.print(f"[yellow]note:[/] {note}")
    _print_summary(result)


def _print_summary(result) -> None:
    stats = result.stats
    table = Table(title=f"ingest → {result.out}", show_lines=False)
    table.add_column("outcome")
    table.add_column("count", justify="right")
    table.add_row("[green]accepted", str(stats.accepted))
    for reason, n in sorted(stats.rejected.items()):
        table.add_row(f"[red]rejected: {reason}", str(n))
    rejected = sum(stats.rejected.values())
    table.add_row("[bold]actions read", f"[bold]{stats.items_read}")
    console.print(table)
    for name, n in sorted(stats.warnings.items()):
        console.print(f"[yellow]warning:[/] {name}: {n} (see the records' notes)")
    ok = stats.items_read == stats.accepted + rejected
    mark = "[green]ok" if ok else "[red]BROKEN"
    console.print(f"actions read {stats.items_read} = accepted {stats.accepted} + rejected {rejected}: {mark}")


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
