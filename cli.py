"""The `mpi-data` command line: parses arguments, calls the library, shows progress. No logic lives here.

Settings: every option that sets a config field takes its help and shown default from that field (`_opt`) and
reaches the config through `mpi_data.config.load_config` as a dotted override. Errors: a `UserError` from any
command is printed once, as one line (`_Commands`); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
from pathlib import Path
from typing import Annotated, Literal

import click
import typer
from typer.core import TyperGroup, TyperOption

from mpi_data.autolabel.config import AutolabelConfig
from mpi_data.config import load_config
from mpi_data.engines.config import EngineConfig
from mpi_data.errors import UserError
from mpi_data.ingest.config import Recipe


class _PlainDefault(TyperOption):
    """An option whose text default (`show_default="clips"`) shows as `[default: clips]`; Click would write
    `[default: (clips)]`, its mark for a description rather than a value."""

    def _get_default_string(self, *, ctx, show_default_is_str, default_value):
        if show_default_is_str:
            return str(self.show_default)
        return super()._get_default_string(ctx=ctx, show_default_is_str=False, default_value=default_value)


def _plain_defaults(command: click.Command) -> None:
    """Make every option of `command` and of its subcommands a `_PlainDefault` (typer builds them as TyperOption)."""
    for param in command.params:
        if type(param) is TyperOption:
            param.__class__ = _PlainDefault
    for sub in getattr(command, "commands", {}).values():
        _plain_defaults(sub)


class _Commands(TyperGroup):
    """Every command runs here: a `UserError` ends as `error: <message>` and exit status 1. Text defaults show as
    plain values in every command's help (`_PlainDefault`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _plain_defaults(self)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except UserError as e:
            if ctx.params.get("debug"):  # the long form: the traceback and every chained cause, then the line
                traceback.print_exception(e)
            _fail(str(e))


app = typer.Typer(
    cls=_Commands,
    help="Build validated, sharded keyframe-triplet datasets from Ego4D hand-object interactions, and train MPI.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help text is plain: brackets such as "[default: clips]" are text, not markup
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        print(f"mpi-data {version('mpi-data')}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="on an error, print its traceback and causes (the long "
                                        "form) before the one-line message")] = False,
    progress_every: Annotated[float, typer.Option(
        min=0, envvar="MPI_DATA_PROGRESS_EVERY", metavar="SECONDS",
        help="when the output is not a terminal (a log file, a pipe), print a plain progress line per stage at "
             "most every this many seconds (0: on every update) instead of progress bars")] = 10.0,
) -> None:
    """Build validated, sharded keyframe-triplet datasets from Ego4D hand-object interactions, and train MPI."""
    from mpi_data.report import terminal

    terminal.PROGRESS_EVERY = progress_every


def _fail(message: str) -> None:
    from mpi_data.report.terminal import error

    error(message)
    raise typer.Exit(1)


def _opt(model, dotted: str, *flags: str, note: str = "", help: str | None = None, shown: str | None = None):
    """An option for the config field at `dotted` of `model`: help and shown default from the field."""
    *sections, name = dotted.split(".")
    for part in sections:
        model = model.model_fields[part].annotation
    field = model.model_fields[name]
    default = field.default_factory() if field.default_factory else field.default
    shown = shown or (",".join(default) if isinstance(default, (list, tuple)) else "none" if default is None
                      else str(default))
    return typer.Option(*flags, help=(help or field.description or "") + note, show_default=shown)


def _settings(model, args: dict, sections: tuple[str, ...] = ()) -> dict:
    """The dotted overrides of `model` among a command's arguments: each argument named like a field of the model
    (or of one of its `sections`) sets that field."""
    out = {k: v for k, v in args.items() if k in model.model_fields and k not in sections}
    for section in sections:
        fields = model.model_fields[section].annotation.model_fields
        out.update({f"{section}.{k}": v for k, v in args.items() if k in fields})
    return out


def _robot_opt(name: str, note: str = ""):
    from mpi_data.synth.config import RobotWorldConfig

    return _opt(RobotWorldConfig, name, note=note)


def _ingest_opt(dotted: str, *flags: str, note: str = ""):
    return _opt(Recipe, dotted, *flags, note=note)


def _engine_opt(name: str, *flags: str, shown: str | None = None):
    return _opt(EngineConfig, name, *flags, shown=shown)


def _engine_settings(args: dict) -> dict:
    """The `EngineConfig` overrides among a command's arguments (its `--engine` option sets the field `kind`)."""
    return {k: args[a] for k, a in (("kind", "engine"), ("workers", "workers"), ("ray_address", "ray_address"),
                                    ("ray_actors", "ray_actors")) if a in args}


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
    from mpi_data.report.terminal import Bars, console
    from mpi_data.synth import SynthConfig, generate
    from mpi_data.synth.layout import planning_progress

    with Bars() as bars:
        with planning_progress(bars.update):  # the config is planned when it is checked
            cfg = load_config(SynthConfig, None, {"root": str(root), "seed": seed, "num_videos": num_videos,
                                                  "video_seconds": seconds, "width": width, "height": height,
                                                  "gop": gop, "texture": texture})
        truth = generate(cfg, progress=bars.update)
    console.print(f"wrote {root} (ground truth: {truth})")


@app.command("synth-robot")
def synth_robot(
    root: Annotated[Path, typer.Argument(metavar="ROOT", help="folder to write the Ego4D-format root into")],
    tasks: Annotated[str | None, _robot_opt("tasks", ", comma separated")] = None,
    episodes: Annotated[int | None, _robot_opt("episodes")] = None,
    noise: Annotated[float | None, _robot_opt("noise")] = None,
    seed: Annotated[int | None, _robot_opt("seed")] = None,
    camera: Annotated[str | None, _robot_opt("camera")] = None,
    size: Annotated[int | None, _robot_opt("size")] = None,
    appearance: Annotated[Literal["default", "random"] | None, _robot_opt("appearance")] = None,
    render: Annotated[Literal["every", "keyframes"] | None, _robot_opt("render")] = None,
) -> None:
    """Write a robot-interaction root in Ego4D format: Meta-World scripted episodes, contact from the physics."""
    args = dict(locals(), root=str(root))
    from mpi_data.report.terminal import Bars, console
    from mpi_data.synth.robot import RobotWorldConfig, write_robot_world

    cfg = load_config(RobotWorldConfig, None, _settings(RobotWorldConfig, args))
    with Bars() as bars:
        truth = write_robot_world(cfg, progress=bars.update)
    console.print(f"wrote {root} (ground truth: {truth})")


@app.command()
def ingest(
    root: Annotated[str, typer.Argument(metavar="ROOT", help="Ego4D root, as written by the Ego4D CLI: a folder or "
                                        "a URL (s3://bucket/prefix)")],
    out: Annotated[str, typer.Argument(metavar="OUT", help="output folder of the build, or a URL: built in a local "
                                       "staging folder, then uploaded with index.json last")],
    recipe: Annotated[Path | None, typer.Option(help="TOML recipe (see pipelines/); options below override it")] = None,
    annotations: Annotated[list[str] | None, typer.Option(
        "--annotations", help="annotation file to read (repeatable); default: detect under ROOT")] = None,
    videos: Annotated[Literal["clips", "full_scale", "auto"] | None, _ingest_opt("ingest.videos")] = None,
    video_uids: Annotated[Path | None, typer.Option(
        "--video-uids", help="file of uids to build, one per line (the Ego4D CLI's --video_uid_file): clip uids "
        "with --videos clips or auto, video uids with full_scale; a manifest-only build writes OUT/video_uids.txt",
        show_default="all")] = None,
    max_videos: Annotated[int | None, _ingest_opt("ingest.max_videos")] = None,
    video_fraction: Annotated[float | None, _ingest_opt("ingest.video_fraction")] = None,
    val_fraction: Annotated[float | None, _ingest_opt("ingest.val_fraction")] = None,
    keep_going: Annotated[bool | None, _ingest_opt("ingest.keep_going")] = None,
    image_size: Annotated[int | None, _ingest_opt("frames.image_size")] = None,
    crop: Annotated[Literal["center", "full"] | None, _ingest_opt("frames.crop")] = None,
    image_format: Annotated[Literal["jpeg", "png"] | None, _ingest_opt("frames.image_format")] = None,
    quality: Annotated[int | None, _ingest_opt("frames.quality")] = None,
    min_visible: Annotated[float | None, _ingest_opt("frames.min_visible")] = None,
    variant: Annotated[Literal["keyframes", "sequential"] | None, _ingest_opt("frames.variant")] = None,
    stride: Annotated[int | None, _ingest_opt("frames.stride")] = None,
    formats: Annotated[str | None, _ingest_opt("shards.formats", "--format", note=", comma separated")] = None,
    shard_samples: Annotated[int | None, _ingest_opt("shards.shard_samples")] = None,
    shard_bytes: Annotated[int | None, _ingest_opt("shards.shard_bytes")] = None,
    seed: Annotated[int | None, _ingest_opt("shards.seed")] = None,
    workers: Annotated[int | None, _engine_opt("workers", shown="one per core")] = None,
    engine: Annotated[Literal["local", "ray"] | None, _engine_opt("kind", "--engine")] = None,
    ray_address: Annotated[str | None, _engine_opt("ray_address", shown="start a local Ray")] = None,
    manifest_only: Annotated[bool, typer.Option(help="read annotations only: manifest, rejects and index")] = False,
    overwrite: Annotated[
        bool, typer.Option(help="replace a build of another recipe in OUT (never a folder that holds no build)")
    ] = False,
) -> None:
    """Build OUT from an Ego4D root: every action accepted (frames, boxes, text in shards) or rejected with a reason.

    A killed or interrupted build resumes when rerun; a finished one is left as it is. One run at a time per OUT.
    """
    args = dict(locals())
    import signal

    from mpi_data.ego4d.select import read_uid_file
    from mpi_data.ingest import ingest as run_ingest
    from mpi_data.report.terminal import Bars, console, ingest_summary

    # past a file-size limit (ulimit -f) a write fails with EFBIG, reported below, instead of killing the process
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    args.update(annotations=annotations or [], formats=formats.split(",") if formats else None,
                video_uids=read_uid_file(video_uids) if video_uids else None)
    cfg = load_config(Recipe, recipe, _settings(Recipe, args, ("ingest", "frames", "shards")))
    where = load_config(EngineConfig, None, _engine_settings(args))
    try:
        with Bars() as bars:
            result = run_ingest(cfg, out, engine=where, manifest_only=manifest_only, overwrite=overwrite,
                                progress=bars.update)
    except KeyboardInterrupt:
        console.print(f"[bold red]interrupted:[/] the workers are stopped; {out} keeps what was finished: "
                      "rerun the same command to resume", soft_wrap=True, highlight=False)
        raise typer.Exit(130) from None
    for note in result.notes:
        console.print(f"[yellow]note:[/] {note}")
    if result.up_to_date:
        console.print(f"{out} is already built with this recipe: nothing to do")
    ingest_summary(result)


@app.command()
def validate(out: Annotated[str, typer.Argument(metavar="OUT", help="a built output folder or URL (s3://bucket/prefix)")]) -> None:
    """Check a build: index vs files (sha256, counts), schema, image sizes, boxes, unique ids, formats agree."""
    from mpi_data.report.terminal import console, validate_summary
    from mpi_data.shards.validate import validate as run_validate

    with console.status(f"validating {out}"):
        report = run_validate(out)
    validate_summary(out, report)
    if not report.ok:
        raise typer.Exit(1)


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
    from mpi_data.report.terminal import console
    from mpi_data.storage import is_url

    target = sheet or (Path("inspect.png") if is_url(out) else Path(out) / "inspect.png")
    count = run_inspect(out, target, n=n, split=split)
    console.print(f"wrote {target} ({count} samples)")


def _export_opt(name: str):
    from mpi_data.export.config import FiftyOneExport

    shown = {"name": "the build folder's name and the first 8 hex digits of its index's sha256",
             "media": "FiftyOne's default_dataset_dir/mpi-data/NAME"}
    return _opt(FiftyOneExport, name, shown=shown.get(name))


def _fiftyone_export(out: str, name: str | None, root: str | None, media: Path | None, overwrite: bool):
    """The FiftyOne export of `export` and `view`, with its progress and closing note."""
    from mpi_data.export.config import FiftyOneExport
    from mpi_data.export.dataset import export_fiftyone
    from mpi_data.report.terminal import Bars, export_summary

    cfg = load_config(FiftyOneExport, None, {"out": out, "name": name, "root": root, "media": media,
                                             "overwrite": overwrite})
    with Bars() as bars:
        result = export_fiftyone(cfg, progress=bars.update)
    export_summary(result)
    return result


@app.command()
def export(
    out: Annotated[str, typer.Argument(metavar="OUT", help="a built output folder or URL (s3://bucket/prefix)")],
    dest: Annotated[Path | None, typer.Argument(metavar="[DEST]", help="with --format coco: the folder for the "
                                                "COCO files and their images")] = None,
    format: Annotated[Literal["coco", "fiftyone"], typer.Option(
        "--format", help="coco: one COCO detection file per split and frame role, in DEST; fiftyone: a FiftyOne "
                         "grouped dataset (needs the view extra)")] = ...,
    name: Annotated[str | None, _export_opt("name")] = None,
    root: Annotated[str | None, _export_opt("root")] = None,
    media: Annotated[Path | None, _export_opt("media")] = None,
    overwrite: Annotated[bool, typer.Option(
        help="coco: replace the split folders an export wrote in DEST; fiftyone: replace a dataset of that name "
             "that mpi-data did not export")] = False,
) -> None:
    """Export a build for the tools of the field: COCO detection files, or a FiftyOne dataset (with its rejects)."""
    from mpi_data.report.terminal import Bars, coco_summary

    if format == "coco":
        from mpi_data.export.coco import export_coco

        if dest is None:
            _fail("--format coco writes its files into DEST: give a folder after OUT")
        if name or root or media:
            _fail("--name, --root and --media are settings of --format fiftyone")
        with Bars() as bars:
            result = export_coco(out, dest, overwrite=overwrite, progress=bars.update)
        coco_summary(result)
        return
    if dest is not None:
        _fail(f"--format fiftyone writes a FiftyOne dataset, not files: leave out DEST ({dest}); --media names "
              "the folder of its images")
    _fiftyone_export(out, name, root, media, overwrite)


@app.command()
def view(
    out: Annotated[str, typer.Argument(metavar="OUT", help="a built output folder or URL (s3://bucket/prefix)")],
    name: Annotated[str | None, _export_opt("name")] = None,
    root: Annotated[str | None, _export_opt("root")] = None,
    media: Annotated[Path | None, _export_opt("media")] = None,
    port: Annotated[int, typer.Option(min=1, max=65535, help="local port of the App (it listens on 127.0.0.1 "
                                      "only)")] = 5151,
) -> None:
    """Open a build in the FiftyOne App: export it first when the dataset is missing or out of date, then serve the
    App on 127.0.0.1 and print its address; Ctrl-C stops it."""
    import signal

    from mpi_data.export.app import import_fiftyone, launch
    from mpi_data.report.terminal import console

    result = _fiftyone_export(out, name, root, media, False)
    fo = import_fiftyone("mpi-data view")
    session, url = launch(fo, result.name, port)

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)  # `kill` stops the App as Ctrl-C does
    console.print(f"the FiftyOne App on {result.name}: {url} (Ctrl-C stops it)", markup=False, highlight=False,
                  soft_wrap=True)
    try:
        session.wait(-1)
    except KeyboardInterrupt:
        console.print("stopped the App")
    finally:
        session.close()


def _label_opt(name: str):
    return _opt(AutolabelConfig, name)


@app.command()
def autolabel(
    src: Annotated[str, typer.Argument(metavar="SRC", help="a built dataset: folder or URL (s3://bucket/prefix)")],
    out: Annotated[str, typer.Argument(metavar="OUT", help="new folder or URL (s3://bucket/prefix) for the labelled "
                                       "version (lineage in its index.json)")],
    model: Annotated[str | None, _label_opt("model")] = None,
    backend: Annotated[Literal["transformers", "openai"] | None, _label_opt("backend")] = None,
    mode: Annotated[Literal["fill-missing", "replace", "add"] | None, _label_opt("mode")] = None,
    prompt: Annotated[Path | None, _label_opt("prompt")] = None,
    image_mode: Annotated[Literal["pair", "side-by-side"] | None, _label_opt("image_mode")] = None,
    batch_size: Annotated[int | None, _label_opt("batch_size")] = None,
    device: Annotated[str | None, _label_opt("device")] = None,
    dtype: Annotated[str | None, _label_opt("dtype")] = None,
    url: Annotated[str | None, _label_opt("url")] = None,
    api_key_env: Annotated[str | None, _label_opt("api_key_env")] = None,
    concurrency: Annotated[int | None, _label_opt("concurrency")] = None,
    timeout_s: Annotated[float | None, _label_opt("timeout_s")] = None,
    max_retries: Annotated[int | None, _label_opt("max_retries")] = None,
    fraction: Annotated[float | None, _label_opt("fraction")] = None,
    boxes: Annotated[bool, _label_opt("boxes")] = False,
    detector: Annotated[str | None, _label_opt("detector")] = None,
    box_threshold: Annotated[float | None, _label_opt("box_threshold")] = None,
    engine: Annotated[Literal["local", "ray"] | None, _engine_opt("kind", "--engine")] = None,
    ray_address: Annotated[str | None, _engine_opt("ray_address", shown="start a local Ray")] = None,
    ray_actors: Annotated[int | None, _engine_opt("ray_actors")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML file with any other autolabel setting")] = None,
    overwrite: Annotated[bool, _label_opt("overwrite")] = False,
) -> None:
    """Caption a built dataset with a VLM (local transformers model or OpenAI-compatible server); optional boxes."""
    args = dict(locals(), boxes=boxes or None)
    from mpi_data.autolabel import autolabel as run_autolabel
    from mpi_data.report.terminal import Bars, autolabel_summary

    settings = {**_settings(AutolabelConfig, {k: v for k, v in args.items() if k != "engine"}),
                **{f"engine.{k}": v for k, v in _engine_settings(args).items()}}
    cfg = load_config(AutolabelConfig, config, settings)
    with Bars() as bars:
        result = run_autolabel(cfg, progress=lambda d, t: bars.update("autolabel", d, t))
    autolabel_summary(out, result)


def _train_opt(name: str, help: str | None = None, flags: tuple[str, ...] = (), note: str = ""):
    from mpi_data.train.config import ABLATIONS, TrainConfig

    if name in ABLATIONS:
        return _opt(TrainConfig, ABLATIONS[name].target, help=ABLATIONS[name].help,
                    shown="on" if name == "language" else None)
    return _opt(TrainConfig, name, *flags, help=help, note=note)


def _format_last(record: dict) -> str:
    """A metrics record as `step 40, epoch 6.667, lr 1.25e-05, loss 0.8123, ...` (3-4 significant digits)."""
    from mpi_data.report.terminal import format_number

    return ", ".join(f"{k} {format_number(v, 3 if k == 'lr' else 4)}" for k, v in record.items()
                     if isinstance(v, (int, float)))


@app.command()
def train(
    shards: Annotated[str, typer.Option(help="a finished mpi-data build to train on: folder or URL (s3://bucket/prefix)")],
    config: Annotated[Path | None, typer.Option(
        help="TOML training recipe (pipelines/mpi-tiny.toml, mpi-small.toml, mpi-base.toml); options override "
             "it. Without it the defaults of the `small` preset are used (ViT-S/16, 200 epochs, effective batch "
             "1024): pass pipelines/mpi-tiny.toml for a short CPU run", show_default="none: the small preset")] = None,
    # not `--run`: torchrun would read that as an abbreviation of its own `--run-path` and stop
    run: Annotated[Path, typer.Option("--run-dir", help="run folder for checkpoints, metrics.jsonl and loss.png")] = Path(
        "runs/mpi"),
    resume: Annotated[bool, typer.Option(help="continue from RUN_DIR/last.pt exactly (a changed --max-steps or "
                                              "--epochs is refused: see --extend-schedule)")] = False,
    extend_schedule: Annotated[bool, typer.Option(
        help="with --resume and a new --max-steps / --epochs: from the resume step on, the lr follows the schedule "
             "of the new length (warm-up and cosine over the new total, so it may jump); the change is printed "
             "and kept in the checkpoint")] = False,
    init_from: Annotated[Path | None, typer.Option(help="start a new run from these weights: a checkpoint of ours, "
                                                        "or a released MPI folder (checkpoints/mpi-small) with "
                                                        "--config pipelines/mpi-small.toml")] = None,
    p: Annotated[float | None, _train_opt("p")] = None,
    frames: Annotated[Literal["keyframes", "sequential"] | None, _train_opt("frames")] = None,
    decoder: Annotated[Literal["none", "prediction", "detection", "both"] | None, _train_opt("decoder")] = None,
    causality: Annotated[Literal["deformable", "dual-frame"] | None, _train_opt("causality")] = None,
    language: Annotated[Literal["on", "off"] | None, _train_opt("language")] = None,
    det_target: Annotated[Literal["unseen", "seen"] | None, _train_opt("det_target")] = None,
    data_fraction: Annotated[float | None, _train_opt("data_fraction")] = None,
    caption_source: Annotated[Literal["active", "human", "auto"] | None, _train_opt("caption_source")] = None,
    max_steps: Annotated[int | None, _train_opt("max_steps")] = None,
    epochs: Annotated[int | None, _train_opt("epochs")] = None,
    batch_size: Annotated[int | None, _train_opt("loader.batch_size", "samples per micro-batch per process")] = None,
    effective_batch: Annotated[int | None, _train_opt("effective_batch")] = None,
    num_workers: Annotated[int | None, _train_opt("num_workers")] = None,
    device: Annotated[str | None, _train_opt("device")] = None,
    seed: Annotated[int | None, _train_opt("seed")] = None,
    checkpoint_every: Annotated[int | None, _train_opt("checkpoint_every")] = None,
    keep_last: Annotated[int | None, _train_opt("retention.keep_last")] = None,
    keep_every: Annotated[int | None, _train_opt("retention.keep_every")] = None,
    keep_best: Annotated[bool | None, _train_opt("retention.keep_best", flags=("--keep-best/--no-keep-best",))] = None,
    precision: Annotated[Literal["fp32", "bf16"] | None, _train_opt("precision")] = None,
    log_every: Annotated[int | None, _train_opt("log_every")] = None,
    loggers: Annotated[str | None, _train_opt("loggers", flags=("--logger",), note="; comma separated")] = None,
    val_every: Annotated[int | None, _train_opt("val_every")] = None,
    val_batches: Annotated[int | None, _train_opt("val_batches")] = None,
    on_corrupt: Annotated[Literal["stop", "skip"] | None, _train_opt("loader.on_corrupt")] = None,
    allow_large_model: Annotated[bool | None, _train_opt("allow_large_model", flags=("--allow-large-model",))] = None,
) -> None:
    """Pre-train MPI on a build's shards; each ablation of the paper is one flag. Multi-GPU: torchrun -m cli train."""
    args = dict(locals())
    from mpi_data.report.terminal import Bars, console, log_to_console
    from mpi_data.train.config import ABLATIONS, TrainConfig, load_train_config
    from mpi_data.train.loop import train as run_train

    flags = {k: v for k, v in args.items() if k in ABLATIONS}
    args["loggers"] = [name.strip() for name in loggers.split(",")] if loggers else None
    cfg = load_train_config(config, {**_settings(TrainConfig, args), **flags, "loader.batch_size": batch_size,
                                     "loader.on_corrupt": on_corrupt, "retention.keep_last": keep_last,
                                     "retention.keep_every": keep_every, "retention.keep_best": keep_best})
    master = os.environ.get("RANK", "0") == "0"  # under torchrun every rank runs this command
    if master:
        console.print(f"recipe: {config}" if config else "recipe: none given (--config): the defaults of the "
                      "small preset", markup=False, highlight=False)
    with log_to_console("mpi_data.train"), Bars() as bars:
        result = run_train(cfg, shards, run, resume=resume, init_from=init_from, extend_schedule=extend_schedule,
                           on_step=lambda s, t, m: bars.update("train", s, t, m))
    if not master:
        return
    console.print(f"trained {result.step}/{result.total_steps} steps → {result.checkpoint}")
    console.print(f"last logged: {_format_last(result.last)}", markup=False, highlight=False)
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
    from mpi_data.report.terminal import console
    from mpi_data.train.ablate import ablate as run_ablate

    def on_run(name, index, total, status):
        console.print(f"[{index + 1}/{total}] {name}: {status}")

    table = run_ablate(shards, grid, runs, base_config, sequential_shards=sequential_shards, on_run=on_run,
                       evaluate=evaluate)
    console.print(Path(table).read_text())


@app.command()
def probe(
    checkpoint: Annotated[Path, typer.Option(help="a training checkpoint (RUN/last.pt)")],
    shards: Annotated[str, typer.Option(help="the build to probe on: folder or URL (s3://bucket/prefix)")],
) -> None:
    """Where-to-interact probe: a linear box head on the frozen aggregated feature, scored as mean IoU and AP@0.5;
    then the checkpoint's pre-training losses on val, each beside its no-learning baseline."""
    from mpi_data.report.terminal import held_out_summary, probe_summary
    from mpi_data.train.heldout import checkpoint_held_out
    from mpi_data.train.probe import probe as run_probe

    result = run_probe(checkpoint, shards)
    probe_summary(result)
    if result.val_source == "val":
        held_out_summary(checkpoint_held_out(checkpoint, shards, "val"))


eval_app = typer.Typer(help="Downstream evaluation of frozen encoders (behaviour cloning in simulation).",
                       no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def _eval_opt(dotted: str, note: str = ""):
    from mpi_data.eval.config import MetaWorldConfig

    return _opt(MetaWorldConfig, dotted, note=note)


@eval_app.command("metaworld")
def eval_metaworld(
    encoder: Annotated[list[str], typer.Option(
        help="what the policy sees (repeatable, one table row each): a checkpoint or released MPI folder, 'state' "
             "(privileged simulator state), 'pixels' (32x32 frames), 'conv' (a ConvNet trained from scratch on 64x64 "
             "frames) or random:RECIPE.toml (a random-init encoder)")],
    tasks: Annotated[list[str] | None, _eval_opt("tasks", "; comma separated or repeated")] = None,
    demos: Annotated[int | None, _eval_opt("demos")] = None,
    episodes: Annotated[int | None, _eval_opt("episodes")] = None,
    seeds: Annotated[int | None, _eval_opt("seeds")] = None,
    camera: Annotated[str | None, _eval_opt("camera")] = None,
    image_size: Annotated[int | None, _eval_opt("image_size")] = None,
    quality: Annotated[Literal["fast", "full"] | None, _eval_opt("quality")] = None,
    horizon: Annotated[int | None, _eval_opt("horizon")] = None,
    benchmark_seed: Annotated[int | None, _eval_opt("benchmark_seed")] = None,
    features: Annotated[Literal["aggregate", "tokens", "pcmap"] | None, _eval_opt("features")] = None,
    shift: Annotated[Literal["none", "appearance"] | None, _eval_opt("shift")] = None,
    bc_steps: Annotated[int | None, _eval_opt("bc.steps")] = None,
    device: Annotated[str | None, _eval_opt("device")] = None,
    out: Annotated[Path, typer.Option(help="folder for metaworld.json, metaworld.md and metaworld.png")] = Path(
        "runs/eval/metaworld"),
    cache: Annotated[Path, typer.Option(help="demonstration cache, shared by every encoder")] = Path(
        "runs/eval/demos"),
    workers: Annotated[int | None, typer.Option(min=1, help="processes that train and roll out the policies "
                                                "(the numbers do not depend on it)", show_default="one per core")
                       ] = None,
) -> None:
    """Meta-World success of frozen encoders: behaviour cloning on scripted demonstrations, held-out starts."""
    args = dict(locals(), tasks=[t for item in tasks for t in item.split(",") if t] if tasks else None)
    from mpi_data.eval import MetaWorldConfig, evaluate_metaworld
    from mpi_data.report.terminal import Bars, console, log_to_console

    cfg = load_config(MetaWorldConfig, None, {**_settings(MetaWorldConfig, args), "bc.steps": bc_steps})
    with log_to_console("mpi_data.eval", logging.WARNING), Bars() as bars:  # a cached item computed again
        result = evaluate_metaworld(cfg, encoder, out, cache, progress=bars.update, workers=workers)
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
    from mpi_data.report.terminal import console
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
