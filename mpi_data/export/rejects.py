"""The frames of a build's rejects, read again from the Ego4D root it was built from.

A reject row holds its reason, detail, annotation file, JSON path and uids, not its frames, and a build holds no
path of the machine, so the root must be named (`--root`). The build's annotation files are then read again under
that root by the same reader and recipe (`ego4d.Ego4DReader`, whose `on_reject` hands over each rejected action with
its keyframes and boxes as annotated); a file whose sha256 is not the one `index.json` recorded is not used. Rejects
of the annotation stage are found again by (annotation file, JSON path, reason); those of the frame stage (which
name their sample) by sample id, among the candidates the reader accepts. Their keyframes are decoded frame-exactly
(`frames.decode`) from the video ingest would read, one video at a time, as whole source frames with the boxes in
source pixels: a rule about where a box lies is judged on the frame it was drawn on, not on a crop.

What cannot carry frames, and why, is counted by reason (`RejectFrames.without`), never dropped in silence:
`NO_FRAMES` holds the reasons that never have frames; any other reject lacks them when the video is missing or does
not open, when none of its keyframes decodes, or when its action is not found again in the root's annotations.
A reject some of whose keyframes decode keeps those (`missing` says why the others are not there).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mpi_data.errors import UserError
from mpi_data.export.build import Build
from mpi_data.records import FRAME_SLOTS, Reject, RejectReason
from mpi_data.shards.index import REJECTS
from mpi_data.shards.tables import read_records
from mpi_data.storage import location

R = RejectReason
NO_FRAMES = {
    R.redacted_interval: "a redacted interval's actions are withheld: there is no action, so no keyframe",
    R.no_frames: "the action has no frames in the annotation",
    R.schema_error: "the item does not parse, so its keyframes cannot be read",
    R.unsafe_id: "its uid could name a path outside the root, so no video of it is ever opened",
}
NO_ROOT = ("no --root given: a build records no path of the machine, so the Ego4D root it was built from must be "
           "named for the frames of its rejects")


@dataclass(frozen=True)
class RejectBox:
    """A box as annotated, in pixels of the source frame (it may have no area, or lie outside the frame)."""

    object_type: str
    noun: str | None
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass(frozen=True)
class RejectFrame:
    number: int  # the frame number decoded, in the video kind of `RejectSample.videos`
    video_frame: int  # in the full-scale video
    clip_frame: int  # in the clip
    boxes: tuple[RejectBox, ...]
    image: bytes | None = None  # JPEG of the whole source frame
    width: int = 0
    height: int = 0


@dataclass
class RejectSample:
    """One reject with the keyframes that decoded; `missing`: slot -> why its frame is not there."""

    index: int  # its row in rejects.parquet
    reject: Reject
    videos: str
    video_file: str
    fps: float
    frames: dict[str, RejectFrame]
    missing: dict[str, str] = field(default_factory=dict)


@dataclass
class RejectFrames:
    """The rejects that carry frames (`samples`, in rejects.parquet order) and, by reason and why, those that do
    not."""

    total: int = 0
    samples: list[RejectSample] = field(default_factory=list)
    without: Counter = field(default_factory=Counter)  # (reason, why) -> count

    def without_by_reason(self) -> dict[str, int]:
        out: Counter = Counter()
        for (reason, _), n in self.without.items():
            out[reason] += n
        return dict(sorted(out.items()))


def _record_frames(row: dict) -> tuple[str, str, float, dict[str, RejectFrame]]:
    """(videos, video_file, fps, frames) of an accepted candidate's record row (a frame-stage reject)."""
    src = row["source"]
    frames = {}
    for slot in FRAME_SLOTS:
        f = row[slot]
        boxes = tuple(RejectBox(b["object_type"], b.get("noun_readable") or b.get("noun"), b["x0"], b["y0"], b["x1"],
                                b["y1"]) for b in f["boxes"])
        frames[slot] = RejectFrame(f["clip_frame"] if src["videos"] == "clips" else f["video_frame"],
                                   f["video_frame"], f["clip_frame"], boxes)
    return src["videos"], src["video_file"], float(src["fps"]), frames


def _action_frames(action) -> dict[str, RejectFrame]:
    """The frames of a rejected action (`ego4d.reader.RejectedAction`) from its keyframes as annotated."""
    frames = {}
    for slot, k in action.keyframes.items():
        boxes = tuple(RejectBox(b.object_type, b.freeform_noun or b.structured_noun, b.bbox.x, b.bbox.y,
                                b.bbox.x + b.bbox.width, b.bbox.y + b.bbox.height) for b in k.boxes)
        frames[slot] = RejectFrame(k.clip_frame_number if action.videos == "clips" else k.frame_number,
                                   k.frame_number, k.clip_frame_number, boxes)
    return frames


def _find_again(build: Build, root, rejects: list[tuple[int, Reject]], result: RejectFrames) -> list[RejectSample]:
    """The rejects found again in ROOT's annotations, with their keyframes (not yet decoded); the others are
    counted in `result.without`."""
    from mpi_data.ingest.config import IngestConfig

    wanted = [(i, r) for i, r in rejects if r.reason not in NO_FRAMES]
    recipe = (build.index.recipe or {}).get("ingest") or {}
    settings = {k: v for k, v in recipe.items() if k in IngestConfig.model_fields and k != "root"}
    sources = {str(s.get("file")): s for s in (getattr(build.index, "sources", None) or []) if isinstance(s, dict)}
    found: dict[int, RejectSample] = {}
    why_not: dict[int, str] = {}
    for name, source in sources.items():
        ours = [(i, r) for i, r in wanted if r.annotation_file == name]
        if not ours:
            continue
        path = location(root) / name
        if "@sha256:" in name:
            why = "its annotation file was outside the root when the build was made, so it has no path under it"
        elif not path.is_file():
            why = f"{name} is not under the root given"
        else:
            here = _read_again(path, IngestConfig(root=str(root), **settings), ours)
            why = None if here.pop("sha256") == source.get("sha256") else \
                f"{name} under the root given is not the file the build read (its sha256 differs)"
            if why is None:
                found.update(here)
        for i, _ in ours:
            if why is not None:
                why_not[i] = why
            elif i not in found:
                why_not[i] = "its action is not found again in the root's annotation file"
    for i, r in wanted:
        if i not in found:
            why = why_not.get(i, f"{r.annotation_file} is not among the build's sources")
            result.without[(r.reason.value, why)] += 1
    return [found[i] for i in sorted(found)]


def _read_again(path, cfg, rejects: list[tuple[int, Reject]]) -> dict:
    """{row in rejects.parquet: its `RejectSample`} of the `rejects` of one annotation file read again by the
    reader ingest uses, with the build's recipe (`cfg`); under "sha256" the file's checksum as read."""
    from mpi_data.ego4d.reader import Ego4DReader
    by_path = {(r.json_path, r.reason.value): (i, r) for i, r in rejects if r.sample_id is None}
    by_sample = {r.sample_id: (i, r) for i, r in rejects if r.sample_id is not None}
    here: dict = {}

    def keep(action) -> None:
        hit = by_path.get((action.reject["json_path"], action.reject["reason"]))
        if hit is not None:
            i, r = hit
            here[i] = RejectSample(i, r, action.videos, action.video_file, action.fps, _action_frames(action))

    reader = Ego4DReader(cfg, on_reject=keep)
    for accepted, row in reader.read_rows(path):
        if accepted and (hit := by_sample.get(row["sample_id"])) is not None:
            i, r = hit
            here[i] = RejectSample(i, r, *_record_frames(row))
    here["sha256"] = reader.sources[-1].sha256
    return here


def _decode(root, samples: list[RejectSample], result: RejectFrames) -> Iterator[RejectSample]:
    """Decode the keyframes of `samples`, one video at a time (in order of first appearance); each sample with at
    least one frame is yielded, the others are counted in `result.without`."""
    from mpi_data.frames.decode import FrameFailure, decode_frames
    from mpi_data.frames.encode import encode_image
    from mpi_data.frames.extract import video_on_disk
    from mpi_data.frames.probe import VideoError, probe_video

    by_video: dict[tuple[str, float], list[RejectSample]] = defaultdict(list)
    for s in samples:
        if s.frames:
            by_video[(s.video_file, s.fps)].append(s)
        else:
            result.without[(s.reject.reason.value, "the annotation gives none of its pre, pnr and post frames")] += 1
    for (video_file, fps), group in by_video.items():
        numbers = sorted({f.number for s in group for f in s.frames.values()})
        try:
            with video_on_disk(root, video_file) as path:
                info = probe_video(path, fps=fps)
                decoded = dict(decode_frames(path, numbers, info=info,
                                             keep=lambda rgb: (encode_image(rgb, "jpeg", 90), rgb.shape)))
        except VideoError as e:
            why = {R.video_missing: "the video is not under the root given"}.get(e.reason, "the video does not open")
            for s in group:
                result.without[(s.reject.reason.value, f"{why} ({e.reason.value})")] += 1
            continue
        for s in group:
            frames, failed = {}, set()
            for slot, f in s.frames.items():
                got = decoded.get(f.number)
                if isinstance(got, FrameFailure):
                    s.missing[slot] = f"frame {f.number}: {got.reason.value} ({got.detail})"
                    failed.add(got.reason.value)
                else:
                    image, shape = got
                    frames[slot] = RejectFrame(f.number, f.video_frame, f.clip_frame, f.boxes, image, shape[1],
                                               shape[0])
            for slot in FRAME_SLOTS:
                if slot not in s.frames:
                    s.missing[slot] = "the action has no such keyframe in the annotation"
            s.frames = {slot: frames[slot] for slot in FRAME_SLOTS if slot in frames}
            if frames:
                yield s
            else:
                why = f"none of its keyframes decodes ({', '.join(sorted(failed))})"
                result.without[(s.reject.reason.value, why)] += 1


def reject_frames(build: Build, root: Path | str | None) -> tuple[RejectFrames, Iterator[RejectSample]]:
    """The build's rejects: the counts (filled in as the iterator runs: read it to the end before reading
    `without`) and an iterator of those that carry frames. `root`: the Ego4D root of the build, or None."""
    path = location(build.out) / REJECTS
    if not path.exists():
        raise UserError(f"{path} not found: {build.out} is not a finished mpi-data build")
    rejects = list(enumerate(read_records(path, Reject)))
    result = RejectFrames(total=len(rejects))
    for _, r in rejects:
        if r.reason in NO_FRAMES:
            result.without[(r.reason.value, NO_FRAMES[r.reason])] += 1
        elif root is None:
            result.without[(r.reason.value, NO_ROOT)] += 1
    if root is None:
        return result, iter(())
    if not location(root).exists():
        raise UserError(f"--root {root} does not exist")
    return result, _decode(root, _find_again(build, root, rejects, result), result)
