"""`mpi-data export OUT --format fiftyone --name NAME`: a build as a FiftyOne grouped dataset.

One group per sample, with the slices `init`, `trans` and `final` (the default slice is `trans`). Each slice is a
sample of its own image with:

    ground_truth   fo.Detections of the annotated boxes (label: the box role; noun, instance_number, visible)
    caption, caption_source, narration, verb, noun, split, sample_id, video_uid, clip_uid, action_uid,
    video_file (the source video), frame_number (in the full-scale video), clip_frame
and, for an autolabel build (an index with `lineage`), the second caption and the model's boxes beside the human
ones: human_caption, auto_caption, auto_caption_source, auto_boxes (fo.Detections, confidence: the detector's
score). Boxes are the stored ones made relative, `[x0 / w, y0 / h, (x1 - x0) / w, (y1 - y0) / h]` of the stored
image (`build.relative_box`).

Rejects whose frames can be read (`rejects.reject_frames`, with `--root`) are groups of their own, tagged `rejected`,
with reject_reason, reject_detail, annotation_file, json_path, the uids, video_file, frame_number and the boxes as
annotated on the whole source frame; `missing_frames` says why a slice is absent. The dataset's `info` counts the
rejects that carry no frames, by reason, with why.

The build is read shard by shard, and each shard's samples are added in one batch, so memory stays that of one
shard. Images are written as files (FiftyOne shows files) under the media folder, by default FiftyOne's
`default_dataset_dir`/mpi-data/NAME. The dataset is persistent; `info["mpi_data"]` holds the build's index sha256
and the root, written last: a dataset whose key differs (another build, a killed export) is replaced by the next
export, and a dataset of that name that mpi-data did not make is left alone unless `overwrite`.
"""

from __future__ import annotations

import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from mpi_data.export.app import database, import_fiftyone
from mpi_data.export.build import Build, image_suffix, open_build, relative_box
from mpi_data.export.config import ExportError, FiftyOneExport
from mpi_data.export.rejects import RejectFrames, RejectSample, reject_frames
from mpi_data.records import FRAME_SLOTS, TripletRecord
from mpi_data.storage import is_url

MARK = "mpi_data"  # the key of our entry in the dataset's info
MEDIA_MARK = ".mpi-data-media"  # in a media folder an export wrote, so that only such a folder is ever removed
REJECTED = "rejected"  # the tag of a reject's samples
DEFAULT_SLICE = "trans"
LAYOUT = 1  # of the dataset: a new layout makes every earlier export stale


@dataclass
class FiftyOneResult:
    name: str
    up_to_date: bool
    groups: int = 0  # accepted samples
    rejected_groups: int = 0  # rejects shown with their frames
    rejects: RejectFrames | None = None
    media: Path | None = None
    seconds: float = 0.0  # the whole export
    start_seconds: float = 0.0  # of which: importing FiftyOne and starting its database
    peak_rss_mb: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        """Samples (groups of three slices) per second, once FiftyOne and its database are up."""
        busy = self.seconds - self.start_seconds
        return (self.groups + self.rejected_groups) / busy if busy > 0 else 0.0


def default_name(out: Path | str, index_sha256: str) -> str:
    """The dataset's name when none is given: the build folder's name and the start of its index's sha256, so two
    builds never share one and the same build always finds its own."""
    base = str(out).rstrip("/").rsplit("/", 1)[-1] if is_url(str(out)) else Path(out).resolve().name
    return f"{base}-{index_sha256[:8]}"


def _key(build: Build, root) -> dict:
    return {"index_sha256": build.index_sha256, "root": str(Path(root).resolve()) if root and not is_url(str(root))
            else root, "layout": LAYOUT}


def _detections(fo, boxes, w: int, h: int, auto: bool):
    dets = []
    for b in boxes:
        extra = {"confidence": b.score, "source": b.source} if auto else {}
        dets.append(fo.Detection(label=b.object_type, bounding_box=relative_box(b, w, h), noun=b.noun_readable
                                 or b.noun, instance_number=b.instance_number, visible=b.visible, **extra))
    return fo.Detections(detections=dets)


def _slot_samples(fo, rec: TripletRecord, images: dict[str, bytes], media: Path, autolabel: bool) -> list:
    """The three samples (slices) of one record's group, their images written under `media`."""
    group = fo.Group()
    w, h = rec.geometry.size
    t, s = rec.text, rec.source
    fields = {"sample_id": rec.sample_id, "split": rec.split, "caption": t.caption, "caption_source": t.caption_source,
              "narration": t.narration, "verb": t.verb_readable or t.verb, "noun": t.noun_readable or t.noun,
              "video_uid": s.video_uid, "clip_uid": s.clip_uid, "action_uid": s.action_uid,
              "video_file": s.video_file}
    if autolabel:
        fields.update(human_caption=t.human_caption, auto_caption=t.auto_caption,
                      auto_caption_source=t.auto_caption_source)
    out = []
    for slot in FRAME_SLOTS:
        frame = rec.frames()[slot]
        path = media / rec.split / f"{rec.sample_id}.{slot}{image_suffix(images[slot])}"
        path.write_bytes(images[slot])
        human = [b for b in frame.boxes if b.source == "human"]
        sample = fo.Sample(filepath=str(path), group=group.element(slot),
                           metadata=fo.ImageMetadata(width=w, height=h), frame_number=frame.video_frame,
                           clip_frame=frame.clip_frame, ground_truth=_detections(fo, human, w, h, False), **fields)
        if autolabel:
            sample["auto_boxes"] = _detections(fo, [b for b in frame.boxes if b.source != "human"], w, h, True)
        out.append(sample)
    return out


def _reject_samples(fo, r: RejectSample, media: Path) -> list:
    """The samples of one reject's group: one per keyframe that decoded, the whole source frame."""
    group = fo.Group()
    rej = r.reject
    fields = {"reject_reason": rej.reason.value, "reject_detail": rej.detail, "annotation_file": rej.annotation_file,
              "json_path": rej.json_path, "video_uid": rej.video_uid, "clip_uid": rej.clip_uid,
              "action_uid": rej.action_uid, "sample_id": rej.sample_id, "video_file": r.video_file,
              "missing_frames": "; ".join(f"{k}: {v}" for k, v in r.missing.items()) or None}
    out = []
    for slot, f in r.frames.items():
        path = media / REJECTED / f"{r.index:06d}.{slot}.jpg"
        path.write_bytes(f.image)
        dets = [fo.Detection(label=b.object_type, noun=b.noun, bounding_box=[
            b.x0 / f.width, b.y0 / f.height, (b.x1 - b.x0) / f.width, (b.y1 - b.y0) / f.height]) for b in f.boxes]
        out.append(fo.Sample(filepath=str(path), group=group.element(slot), tags=[REJECTED],
                             metadata=fo.ImageMetadata(width=f.width, height=f.height), frame_number=f.video_frame,
                             clip_frame=f.clip_frame, decoded=f"{'clip_frame' if r.videos == 'clips' else 'frame_number'} "
                             f"{f.number} of {r.video_file}", ground_truth=fo.Detections(detections=dets), **fields))
    return out


def _claim(fo, name: str, key: dict, overwrite: bool) -> tuple[bool, list[str]]:
    """Whether dataset `name` is already this export (up to date); otherwise it is removed (with its media folder)
    when mpi-data made it or `overwrite` says so, and refused when not."""
    if not fo.dataset_exists(name):
        return False, []
    ds = fo.load_dataset(name)
    ours = ds.info.get(MARK)
    if isinstance(ours, dict) and ours.get("key") == key:
        return True, []
    if not isinstance(ours, dict) and not overwrite:
        raise ExportError(f"a FiftyOne dataset named {name!r} exists and mpi-data did not export it: give another "
                          "--name, or --overwrite to replace it")
    note = f"dataset {name!r} held another export ({'another build or root' if ours else 'not of mpi-data'}): replaced"
    media = Path(ours["media"]) if isinstance(ours, dict) and ours.get("media") else None
    ds.delete()
    if media is not None and (media / MEDIA_MARK).is_file():
        shutil.rmtree(media)
    return False, [note]


def export_fiftyone(cfg: FiftyOneExport, progress=None) -> FiftyOneResult:
    """Export the build `cfg.out` as the FiftyOne dataset `cfg.name` (see the module docstring); a dataset that
    is already this export is left as it is (`up_to_date`)."""
    start = time.perf_counter()
    fo = import_fiftyone("mpi-data export --format fiftyone")
    build = open_build(cfg.out)
    name = cfg.name or default_name(cfg.out, build.index_sha256)
    key = _key(build, cfg.root)
    with database(fo):
        exists = fo.dataset_exists(name)  # the first query starts the database
        started = time.perf_counter() - start
        up_to_date, notes = _claim(fo, name, key, cfg.overwrite) if exists else (False, [])
        if up_to_date:
            return FiftyOneResult(name, True)
        media = Path(cfg.media) if cfg.media else Path(fo.config.default_dataset_dir) / "mpi-data" / name
        if media.exists() and any(media.iterdir()) and not (media / MEDIA_MARK).is_file():
            raise ExportError(f"media folder {media} holds files an export did not write: give another --media")
        media.mkdir(parents=True, exist_ok=True)
        (media / MEDIA_MARK).write_text(f"images of the FiftyOne dataset {name}, written by mpi-data export\n")
        result = _write(fo, build, cfg, name, key, media, progress)
    result.notes = notes + result.notes
    result.seconds, result.start_seconds = time.perf_counter() - start, started
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _write(fo, build: Build, cfg: FiftyOneExport, name: str, key: dict, media: Path, progress) -> FiftyOneResult:
    ds = fo.Dataset(name, persistent=True, overwrite=True)
    ds.info = {MARK: {"key": None, "media": str(media)}}  # ours from the start; up to date only at the end
    ds.save()
    ds.add_group_field("group", default=DEFAULT_SLICE)
    autolabel = build.lineage is not None
    result = FiftyOneResult(name, False, media=media)
    for split in build.splits():
        (media / split).mkdir(exist_ok=True)
    for _, samples in build.read():
        batch = [s for rec, images in samples for s in _slot_samples(fo, rec, images, media, autolabel)]
        ds.add_samples(batch, progress=False)
        result.groups += len(samples)
        if progress is not None:
            progress("fiftyone", result.groups, build.samples)
    rejects, with_frames = reject_frames(build, cfg.root)
    (media / REJECTED).mkdir(exist_ok=True)
    batch = []
    for r in with_frames:
        batch += _reject_samples(fo, r, media)
        result.rejected_groups += 1
        if len(batch) >= 300:
            ds.add_samples(batch, progress=False)
            batch = []
        if progress is not None:
            progress("rejects", result.rejected_groups, rejects.total)
    if batch:
        ds.add_samples(batch, progress=False)
    result.rejects = rejects
    without = [{"reason": reason, "why": why, "count": n} for (reason, why), n in sorted(rejects.without.items())]
    ds.info = {MARK: {"key": key, "media": str(media), "samples": result.groups, "rejects": rejects.total,
                      "rejects_with_frames": result.rejected_groups, "rejects_without_frames": without,
                      "lineage": build.lineage is not None}}
    ds.save()
    return result
