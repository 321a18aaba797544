"""The `mpi-data` command line: parses arguments, calls the library, shows progress. No logic lives here."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from mpi_data.records import FramesConfig, IngestConfig, ShardConfig

app = typer.Typer(
    help="Build validated, sharded keyframe-triplet datasets from Ego4D hand-object interactions, and train MPI.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help text is plain: brackets such as "[default: clips]" are text, not markup
    context_settings={"help_option_names": ["-h", "--help"]},
)
# soft wrap: a long line stays one line in a log file, rather than being cut at 80 columns
console = Console(stderr=True, soft_wrap=True)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        print(f"mpi-data {version('mpi-data')}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
) -> None:
    """Build validated, sharded keyframe-triplet datasets from Ego4D hand-object interactions, and train MPI."""


def _fail(message: str) -> None:
    # the message is text: brackets in it ("mpi-data[s3]", "[Errno 2]", a JSON path) are printed, not read as markup
    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True, markup=True, highlight=False)
    raise typer.Exit(1)


def _recipe_option(model, name: str, *flags: str, note: str = ""):
    """An option that overrides recipe field `name` of `model`: its help and shown default come from the field."""
    field = model.model_fields[name]
    default = field.default
    shown = ",".join(default) if isinstance(default, (list, tuple)) else "none" if default is None else str(default)
    return typer.Option(*flags, help=(field.description or "") + note, show_default=shown)


@app.command()
def synth(
    root: Annotated[Path, typer.Argument(metavar="ROOT", help="folder to write the synthetic Ego4D root into")],
    seed: Annotated[int, typer.Option(help="random seed: same seed, same data")] = 0,
    num_videos: Annotated[int, typer.Option(help="number of full-scale videos")] = 3,
    seconds: Annotated[float, typer.Option(help="length of each video in seconds")] = 60.0,
    width: Annotated[int, typer.Option(help="frame width in pixels")] = 640,
    height: Annotated[int, typer.Option(help="frame height in pixels")] = 480,
    gop: Annotated[int, typer.Option(help="keyframe interval of the H.264 encode, in frames")] = 120,
    texture: Annotated[bool, typer.Option(help="a panning, noisy grey texture behind the boxes instead of a "
                                          "gradient (about 3x the encode time)")] = False,
) -> None:
    """Write a synthetic Ego4D-format root (annotations, ego4d.json, clips, full-scale videos) with ground truth."""
    from mpi_data.synth import SynthConfig, generate

    try:
        cfg = SynthConfig(root=root, seed=seed, num_videos=num_videos, video_seconds=seconds, width=width,
                          height=height, gop=gop, texture=texture)
    except ValueError as e:
        _fail(str(e))
    with _Bars() as bars:
        truth = generate(cfg, progress=bars.update)
    console.print(f"wrote {root} (ground truth: {truth})")


@app.command()
def ingest(
    root: Annotated[str, typer.Argument(metavar="ROOT", help="Ego4D root, as written by the Ego4D CLI: a folder or "
                                        "a URL (s3://bucket/prefix)")],
    out: Annotated[str, typer.Argument(metavar="OUT", help="output folder of the build, or a URL: built in a local "
                                       "staging folder, then uploaded with index.json last")],
    recipe: Annotated[Path | None, typer.Option(help="TOML recipe (see pipelines/); options below override it")] = None,
    annotations: Annotated[
        list[str] | None,
        typer.Option("--annotations", help="annotation file to read (repeatable); default: detect under ROOT"),
    ] = None,
    videos: Annotated[Literal["clips", "full_scale"] | None, _recipe_option(IngestConfig, "videos")] = None,
    val_fraction: Annotated[float | None, _recipe_option(IngestConfig, "val_fraction")] = None,
    keep_going: Annotated[bool | None, _recipe_option(IngestConfig, "keep_going")] = None,
    image_size: Annotated[int | None, _recipe_option(FramesConfig, "image_size")] = None,
    crop: Annotated[Literal["center", "full"] | None, _recipe_option(FramesConfig, "crop")] = None,
    image_format: Annotated[Literal["jpeg", "png"] | None, _recipe_option(FramesConfig, "image_format")] = None,
    quality: Annotated[int | None, _recipe_option(FramesConfig, "quality")] = None,
    min_visible: Annotated[float | None, _recipe_option(FramesConfig, "min_visible")] = None,
    variant: Annotated[Literal["keyframes", "sequential"] | None, _recipe_option(FramesConfig, "variant")] = None,
    stride: Annotated[int | None, _recipe_option(FramesConfig, "stride")] = None,
    formats: Annotated[str | None, _recipe_option(ShardConfig, "formats", "--format", note=", comma separated")] = None,
    shard_samples: Annotated[int | None, _recipe_option(ShardConfig, "shard_samples")] = None,
    shard_bytes: Annotated[int | None, _recipe_option(ShardConfig, "shard_bytes")] = None,
    seed: Annotated[int | None, _recipe_option(ShardConfig, "seed")] = None,
    workers: Annotated[int | None, typer.Option(help="video decoding processes, at least 1 (--engine ray: most tasks in flight, default twice the cluster's CPUs)", show_default="one per core")] = None,
    engine: Annotated[Literal["local", "ray"], typer.Option(help="where videos are decoded: local (a process pool) or ray (one Ray task per video on a cluster; ROOT must be readable from every node, OUT only from here); the output is the same")] = "local",
    ray_address: Annotated[str | None, typer.Option(help="Ray cluster to run on with --engine ray (host:port, or auto). Its token is Ray's own (~/.ray/auth_token, RAY_AUTH_TOKEN_PATH or RAY_AUTH_TOKEN); a cluster started with RAY_AUTH_MODE=disabled needs RAY_AUTH_MODE=disabled here too", show_default="start a local Ray")] = None,
    manifest_only: Annotated[bool, typer.Option(help="read annotations only: manifest, rejects and index")] = False,
    overwrite: Annotated[
        bool, typer.Option(help="replace a build of another recipe in OUT (never a folder that holds no build)")
    ] = False,
) -> None:
    """Build OUT from an Ego4D root: every action accepted (frames, boxes, text in shards) or rejected with a reason.

    A killed or interrupted build resumes when rerun; a finished one is left as it is. One run at a time per OUT.
    """
    import signal

    from pydantic import ValidationError

    from mpi_data.ego4d.layout import AnnotationError
    from mpi_data.ingest import IngestError
    from mpi_data.ingest import ingest as run_ingest
    from mpi_data.recipes import load_recipe
    from mpi_data.storage import StorageError

    # past a file-size limit (ulimit -f) a write fails with EFBIG, reported below, instead of killing the process
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    overrides = {
        "ingest": {"videos": videos, "val_fraction": val_fraction, "keep_going": keep_going},
        "frames": {"image_size": image_size, "crop": crop, "image_format": image_format, "quality": quality,
                   "min_visible": min_visible, "variant": variant, "stride": stride},
        "shards": {"formats": formats.split(",") if formats else None, "shard_samples": shard_samples,
                   "shard_bytes": shard_bytes, "seed": seed},
    }
    try:
        cfg = load_recipe(recipe, root=root, annotations=annotations or [], overrides=overrides)
    except (ValidationError, ValueError, OSError) as e:
        _fail(f"recipe: {e}")
    try:
        with _Bars() as bars:
            result = run_ingest(cfg, out, manifest_only=manifest_only, workers=workers, overwrite=overwrite,
                                progress=bars.update, engine=engine, ray_address=ray_address)
    except (AnnotationError, FileNotFoundError, IngestError, StorageError) as e:
        _fail(str(e))
    except KeyboardInterrupt:
        console.print(f"[bold red]interrupted:[/] the workers are stopped; {out} keeps what was finished: "
                      "rerun the same command to resume", soft_wrap=True, highlight=False)
        raise typer.Exit(130) from None
    for note in result.notes:
        console.print(f"[yellow]note:[/] {note}")
    if result.up_to_date:
        console.print(f"{out} is already built with this recipe: nothing to do")
    _print_summary(result)


class _Bars:
    """One rich progress bar per phase."""

    LABELS = {"videos": "encoding videos", "annotations": "reading annotations", "frames": "decoding videos",
              "shards": "writing shards", "upload": "uploading", "autolabel": "labelling samples",
              "train": "training"}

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


@app.command()
def validate(out: Annotated[str, typer.Argument(metavar="OUT", help="a built output folder or URL (s3://bucket/prefix)")]) -> None:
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
        result = (f"[red]{len(errs)} failed" if errs else
                  f"[yellow]not run: {report.not_run[check]}" if check in report.not_run else "[green]ok")
        table.add_row(check, str(report.checked.get(check, 0)), result)
    console.print(table)
    for check in CHECKS:
        for msg in report.errors.get(check, [])[:MAX_LISTED]:
            console.print(f"[red]{check}:[/] {escape(msg)}")
        extra = len(report.errors.get(check, [])) - MAX_LISTED
        if extra > 0:
            console.print(f"[red]{check}:[/] … and {extra} more")
    if not report.ok:
        raise typer.Exit(1)
    console.print(f"[green]{out} is valid")


@app.command()
def inspect(
    out: Annotated[str, typer.Argument(metavar="OUT", help="a built output folder or URL (s3://bucket/prefix)")],
    n: Annotated[int, typer.Option("--n", help="number of samples on the sheet")] = 16,
    sheet: Annotated[Path | None, typer.Option("--out", help="PNG to write [OUT/inspect.png; ./inspect.png when OUT "
                                                         "is a URL]")] = None,
    split: Annotated[str | None, typer.Option(help="only samples of this split")] = None,
) -> None:
    """Draw a contact sheet of triplets (init | trans | final) with every box and the caption."""
    from mpi_data.report.inspect import inspect as run_inspect

    from mpi_data.storage import is_url

    target = sheet or (Path("inspect.png") if is_url(out) else Path(out) / "inspect.png")
    try:
        count = run_inspect(out, target, n=n, split=split)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    console.print(f"wrote {target} ({count} samples)")


def _desc(model, name: str) -> str:
    return model.model_fields[name].description or ""


def _autolabel_help(name: str) -> str:
    from mpi_data.autolabel import AutolabelConfig

    return _desc(AutolabelConfig, name)


@app.command()
def autolabel(
    src: Annotated[str, typer.Argument(metavar="SRC", help="a built dataset: folder or URL (s3://bucket/prefix)")],
    out: Annotated[str, typer.Argument(metavar="OUT", help="new folder or URL (s3://bucket/prefix) for the labelled version (lineage in its "
                                                           "index.json)")],
    model: Annotated[str | None, typer.Option(help=_autolabel_help("model"))] = None,
    backend: Annotated[Literal["transformers", "openai"] | None, typer.Option(help=_autolabel_help("backend"))] = None,
    mode: Annotated[Literal["fill-missing", "replace", "add"] | None, typer.Option(help=_autolabel_help("mode"))] = None,
    prompt: Annotated[Path | None, typer.Option(help=_autolabel_help("prompt"))] = None,
    image_mode: Annotated[Literal["pair", "side-by-side"] | None, typer.Option(help=_autolabel_help("image_mode"))] = None,
    batch_size: Annotated[int | None, typer.Option(help=_autolabel_help("batch_size"))] = None,
    device: Annotated[str | None, typer.Option(help=_autolabel_help("device"))] = None,
    dtype: Annotated[str | None, typer.Option(help=_autolabel_help("dtype"))] = None,
    url: Annotated[str | None, typer.Option(help=_autolabel_help("url"))] = None,
    api_key_env: Annotated[str | None, typer.Option(help=_autolabel_help("api_key_env"))] = None,
    concurrency: Annotated[int | None, typer.Option(help=_autolabel_help("concurrency"))] = None,
    timeout_s: Annotated[float | None, typer.Option(help=_autolabel_help("timeout_s"))] = None,
    max_retries: Annotated[int | None, typer.Option(help=_autolabel_help("max_retries"))] = None,
    fraction: Annotated[float | None, typer.Option(help=_autolabel_help("fraction"))] = None,
    boxes: Annotated[bool, typer.Option(help=_autolabel_help("boxes"))] = False,
    detector: Annotated[str | None, typer.Option(help=_autolabel_help("detector"))] = None,
    box_threshold: Annotated[float | None, typer.Option(help=_autolabel_help("box_threshold"))] = None,
    engine: Annotated[Literal["local", "ray"] | None, typer.Option(help=_autolabel_help("engine"))] = None,
    ray_address: Annotated[str | None, typer.Option(help=_autolabel_help("ray_address"))] = None,
    ray_actors: Annotated[int | None, typer.Option(help=_autolabel_help("ray_actors"))] = None,
    config: Annotated[Path | None, typer.Option(help="TOML file with any other autolabel setting")] = None,
    overwrite: Annotated[bool, typer.Option(help=_autolabel_help("overwrite"))] = False,
) -> None:
    """Caption a built dataset with a VLM (local transformers model or OpenAI-compatible server); optional boxes."""
    import tomllib

    from pydantic import ValidationError

    from mpi_data.autolabel import AutolabelConfig, OutputExists
    from mpi_data.autolabel import autolabel as run_autolabel
    from mpi_data.ray_engine import RayUnavailable
    from mpi_data.storage import StorageError

    values = {}
    if config is not None:
        with open(config, "rb") as f:
            values.update(tomllib.load(f))
    given = {"model": model, "backend": backend, "mode": mode, "prompt": prompt, "image_mode": image_mode,
             "batch_size": batch_size, "device": device, "dtype": dtype, "url": url, "api_key_env": api_key_env,
             "concurrency": concurrency, "timeout_s": timeout_s, "max_retries": max_retries, "fraction": fraction,
             "boxes": boxes or None, "detector": detector, "box_threshold": box_threshold, "engine": engine,
             "ray_address": ray_address, "ray_actors": ray_actors}
    values.update({k: v for k, v in given.items() if v is not None})
    try:
        cfg = AutolabelConfig(src=src, out=out, overwrite=overwrite, **values)
    except (ValidationError, ValueError) as e:
        _fail(str(e))
    with _Bars() as bars:
        try:
            result = run_autolabel(cfg, progress=lambda d, t: bars.update("autolabel", d, t))
        except (OutputExists, StorageError, ValueError, FileNotFoundError, RayUnavailable) as e:
            _fail(str(e))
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


def _train_help(name: str) -> str:
    from mpi_data.train.config import ABLATIONS, TrainConfig

    if name in ABLATIONS:
        return ABLATIONS[name].help
    return _desc(TrainConfig, name)


@app.command()
def train(
    shards: Annotated[str, typer.Option(help="a finished mpi-data build to train on: folder or URL (s3://bucket/prefix)")],
    config: Annotated[Path | None, typer.Option(help="TOML training recipe (pipelines/mpi-tiny.toml, "
                                                      "mpi-small.toml, mpi-base.toml); options override it")] = None,
    # not `--run`: torchrun would read that as an abbreviation of its own `--run-path` and stop
    run: Annotated[Path, typer.Option("--run-dir", help="run folder for checkpoints, metrics.jsonl and loss.png")] = Path(
        "runs/mpi"),
    resume: Annotated[bool, typer.Option(help="continue from RUN_DIR/last.pt exactly")] = False,
    init_from: Annotated[Path | None, typer.Option(help="start a new run from these weights: a checkpoint of ours, "
                                                        "or a released MPI folder (checkpoints/mpi-small) with "
                                                        "--config pipelines/mpi-small.toml")] = None,
    p: Annotated[float | None, typer.Option(help=_train_help("p"))] = None,
    frames: Annotated[Literal["keyframes", "sequential"] | None, typer.Option(help=_train_help("frames"))] = None,
    decoder: Annotated[Literal["none", "prediction", "detection", "both"] | None,
                       typer.Option(help=_train_help("decoder"))] = None,
    causality: Annotated[Literal["deformable", "dual-frame"] | None, typer.Option(help=_train_help("causality"))] = None,
    language: Annotated[Literal["on", "off"] | None, typer.Option(help=_train_help("language"))] = None,
    det_target: Annotated[Literal["unseen", "seen"] | None, typer.Option(help=_train_help("det_target"))] = None,
    data_fraction: Annotated[float | None, typer.Option(help=_train_help("data_fraction"))] = None,
    caption_source: Annotated[Literal["active", "human", "auto"] | None,
                              typer.Option(help=_train_help("caption_source"))] = None,
    max_steps: Annotated[int | None, typer.Option(help=_train_help("max_steps"))] = None,
    epochs: Annotated[int | None, typer.Option(help=_train_help("epochs"))] = None,
    batch_size: Annotated[int | None, typer.Option(help="samples per micro-batch per process")] = None,
    effective_batch: Annotated[int | None, typer.Option(help=_train_help("effective_batch"))] = None,
    num_workers: Annotated[int | None, typer.Option(help=_train_help("num_workers"))] = None,
    device: Annotated[str | None, typer.Option(help=_train_help("device"))] = None,
    seed: Annotated[int | None, typer.Option(help=_train_help("seed"))] = None,
    checkpoint_every: Annotated[int | None, typer.Option(help=_train_help("checkpoint_every"))] = None,
    on_corrupt: Annotated[Literal["stop", "skip"] | None, typer.Option(
        help="a shard or sample failing its checks (sha256, size, count, decode): stop, or skip and count it "
             "[stop]")] = None,
) -> None:
    """Pre-train MPI on a build's shards; each ablation of the paper is one flag. Multi-GPU: torchrun -m cli train."""
    from pydantic import ValidationError

    from mpi_data.train.config import load_train_config
    from mpi_data.train.loop import train as run_train

    overrides = {"p": p, "frames": frames, "decoder": decoder, "causality": causality, "language": language,
                 "det_target": det_target, "data_fraction": data_fraction, "caption_source": caption_source,
                 "max_steps": max_steps, "epochs": epochs, "loader.batch_size": batch_size,
                 "effective_batch": effective_batch, "num_workers": num_workers, "device": device, "seed": seed,
                 "checkpoint_every": checkpoint_every, "loader.on_corrupt": on_corrupt}
    try:
        cfg = load_train_config(config, overrides)
    except (ValidationError, ValueError, OSError) as e:
        _fail(f"training config: {e}")
    with _Bars() as bars:
        try:
            result = run_train(cfg, shards, run, resume=resume, on_step=lambda s, t, m: bars.update("train", s, t),
                               init_from=init_from)
        except (ValueError, FileNotFoundError, FileExistsError) as e:
            _fail(str(e))
    last = {k: round(v, 4) for k, v in result.last.items() if isinstance(v, float)}
    console.print(f"trained {result.step}/{result.total_steps} steps → {result.checkpoint}")
    console.print(f"last logged: {last}")
    if result.corrupt:
        console.print(f"[yellow]skipped {len(result.corrupt)} corrupt sample(s)[/] (first: {result.corrupt[0]})",
                      soft_wrap=True, highlight=False)


@app.command()
def ablate(
    shards: Annotated[Path, typer.Option(help="keyframe build to train on and probe")],
    grid: Annotated[Path, typer.Option(help="base recipe plus named runs of ablation flags")] = Path(
        "pipelines/ablations.toml"),
    runs: Annotated[Path, typer.Option(help="one folder per run plus ablations.md")] = Path("runs/ablations"),
    base_config: Annotated[Path | None, typer.Option(help="replaces the grid's base recipe, e.g. "
                                                          "pipelines/mpi-small.toml")] = None,
    sequential_shards: Annotated[Path | None, typer.Option(
        help="build of the sequential ingest variant, for frames=sequential runs")] = None,
    evaluate: Annotated[Literal["metaworld"] | None, typer.Option(
        "--eval", help="also score every run downstream (settings: the grid's [metaworld] table; needs the eval "
                       "extra)")] = None,
) -> None:
    """Train and probe every run of an ablation grid; write a Markdown table like the paper's."""
    from mpi_data.eval import RenderingUnavailable
    from mpi_data.train.ablate import ablate as run_ablate

    def on_run(name, index, total, status):
        console.print(f"[{index + 1}/{total}] {name}: {status}")

    try:
        table = run_ablate(shards, grid, runs, base_config, sequential_shards=sequential_shards, on_run=on_run,
                           evaluate=evaluate)
    except (ValueError, FileNotFoundError, RenderingUnavailable) as e:
        _fail(str(e))
    console.print(Path(table).read_text())


@app.command()
def probe(
    checkpoint: Annotated[Path, typer.Option(help="a training checkpoint (RUN/last.pt)")],
    shards: Annotated[str, typer.Option(help="the build to probe on: folder or URL (s3://bucket/prefix)")],
) -> None:
    """Where-to-interact probe: a linear box head on the frozen aggregated feature, scored as mean IoU and AP@0.5."""
    from mpi_data.train.probe import probe as run_probe

    try:
        r = run_probe(checkpoint, shards)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    console.print(f"probe ({r.val_source}, {r.n_train} train / {r.n_val} scored): mean IoU {r.mean_iou:.3f}, "
                  f"AP@0.5 {r.ap50:.3f}; mean-box baseline: mean IoU {r.baseline_mean_iou:.3f}, "
                  f"AP@0.5 {r.baseline_ap50:.3f}")
    console.print(r.reading())
    if r.val_source != "val":
        console.print(f"[yellow]warning:[/] this build has no val split: the probe scored {r.n_val} train samples "
                      f"({r.val_source}), which the encoder saw in pre-training, so the score flatters it. Rebuild "
                      "with a larger --val-fraction for a held-out score.")


eval_app = typer.Typer(help="Downstream evaluation of frozen encoders (behaviour cloning in simulation).",
                       no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def _eval_option(name: str, note: str = ""):
    from mpi_data.eval import BCConfig, MetaWorldConfig

    return _recipe_option(BCConfig, "steps", note=note) if name == "bc_steps" else _recipe_option(
        MetaWorldConfig, name, note=note)


@eval_app.command("metaworld")
def eval_metaworld(
    encoder: Annotated[list[str], typer.Option(
        help="what the policy sees (repeatable, one table row each): a checkpoint or released MPI folder, 'state' "
             "(privileged simulator state), 'pixels' (32x32 frames) or random:RECIPE.toml (a random-init encoder)")],
    tasks: Annotated[list[str] | None, _eval_option("tasks", "; comma separated or repeated")] = None,
    demos: Annotated[int | None, _eval_option("demos")] = None,
    episodes: Annotated[int | None, _eval_option("episodes")] = None,
    seeds: Annotated[int | None, _eval_option("seeds")] = None,
    camera: Annotated[str | None, _eval_option("camera")] = None,
    image_size: Annotated[int | None, _eval_option("image_size")] = None,
    quality: Annotated[Literal["fast", "full"] | None, _eval_option("quality")] = None,
    horizon: Annotated[int | None, _eval_option("horizon")] = None,
    benchmark_seed: Annotated[int | None, _eval_option("benchmark_seed")] = None,
    bc_steps: Annotated[int | None, _eval_option("bc_steps")] = None,
    device: Annotated[str | None, _eval_option("device")] = None,
    out: Annotated[Path, typer.Option(help="folder for metaworld.json, metaworld.md and metaworld.png")] = Path(
        "runs/eval/metaworld"),
    cache: Annotated[Path, typer.Option(help="demonstration cache, shared by every encoder")] = Path(
        "runs/eval/demos"),
) -> None:
    """Meta-World success of frozen encoders: behaviour cloning on scripted demonstrations, held-out starts."""
    from pydantic import ValidationError

    from mpi_data.eval import MetaWorldConfig, RenderingUnavailable, evaluate_metaworld

    given = {"tasks": [t for item in tasks for t in item.split(",") if t] if tasks else None, "demos": demos,
             "episodes": episodes, "seeds": seeds, "camera": camera, "image_size": image_size, "quality": quality,
             "horizon": horizon, "benchmark_seed": benchmark_seed,
             "bc": {"steps": bc_steps} if bc_steps is not None else None, "device": device}
    try:
        cfg = MetaWorldConfig(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:
        _fail(f"eval settings: {e}")
    with _Bars() as bars:
        try:
            result = evaluate_metaworld(cfg, encoder, out, cache, progress=bars.update)
        except (RenderingUnavailable, ValueError, FileNotFoundError) as e:
            _fail(str(e))
    console.print((out / "metaworld.md").read_text(), markup=False, highlight=False)
    console.print(f"wrote {out}/metaworld.json, metaworld.md, metaworld.png "
                  f"({len(result['encoders'])} encoder(s) x {len(cfg.tasks)} task(s))")


@app.command()
def schema(
    out: Annotated[Path, typer.Argument(metavar="OUT", help="folder to write the JSON Schema files into")] = Path(
        "schemas"),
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app(prog_name="mpi-data"))
