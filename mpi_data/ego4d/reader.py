"""Ego4D FHO annotation reader: every action read ends as a `TripletRecord` candidate or a `Reject` with a reason.

Files are streamed (one `videos[]` / `clips[]` row in memory at a time) and hashed while they are read. A file of
the plain shape is cut into rows by bracket depth (`layout.split_rows`) and each row is decoded into typed structs
(`structs.py`, msgspec) in one call; a row that does not decode is read again with `ijson` and the pydantic models,
which name the item and the reason; a file that is not of the plain shape, or a row that is not valid JSON, is read
with `ijson` from the row where cutting stopped, so its error is the parser's. Both ways give the same items.
Records and rejects are produced as plain rows, the `model_dump(mode="json")` of `TripletRecord` / `Reject`.
Each action is decided by the ordered rules of `rules.py` (`RULES`), after the reasons given while parsing
(`redacted_interval`, `unsafe_id`, `schema_error`).
A file nested deeper than `layout.MAX_DEPTH`, with a row larger than `layout.MAX_ROW_BYTES`, or with text that is
not Unicode (a lone surrogate escape) stops the read with an `AnnotationError`, like a truncated file.
"""

from __future__ import annotations

import hashlib
import io
import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import ijson
import msgspec
from pydantic import ValidationError

from mpi_data.ego4d import layout, structs
from mpi_data.ego4d.layout import AnnotationError, VideoInfo
from mpi_data.ego4d.models import Interval, NarratedAction, V1Clip, Video
from mpi_data.ego4d.rules import KEYFRAME_TYPES, Candidate, History, KeyFrame, decide, describe, text
from mpi_data.ego4d.text import clean_narration, readable
from mpi_data.ingest.config import IngestConfig
from mpi_data.records import SCHEMA_VERSION, Reject, RejectReason, TripletRecord
from mpi_data.storage import location, resolved

R = RejectReason
# Numbers yajl (ijson) refuses, an integer outside int64 or a double that overflows, are read or skipped by msgspec:
# a row that may hold one is read with ijson. Found on the row with every digit written as 0 and every `E` as `e`:
# a run of 19 digits, or a number token with an exponent of 3 digits or more (`: 1.5e308,`; an `e000` inside a hex
# uid is not one: it runs on to a letter, `-` or `"`).
_ZEROS = bytes.maketrans(b"123456789E", b"000000000e")
_LONG_DIGITS = b"0" * 19
_EXPONENT_TOKEN = re.compile(rb"[:,\[ \t\n\r]-?0+(?:\.0+)?e\+?0{3,}[,\]} \t\n\r]")


@dataclass(frozen=True)
class SourceFile:
    """One annotation file read: what it is and its checksum (computed while parsing)."""

    file: str
    format: str
    dataset: str
    sha256: str
    bytes: int
    version: str | None
    date: str | None
    split: str | None


@dataclass
class ReadStats:
    items_read: int = 0
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    warnings: Counter = field(default_factory=Counter)

    def check(self) -> None:
        total = self.accepted + sum(self.rejected.values())
        if total != self.items_read:
            raise RuntimeError(f"accounting broken: read {self.items_read}, accepted + rejected = {total}")


def v2_split(video_uid: str, val_fraction: float) -> str:
    """Deterministic split by a hash of the video uid, so one video never spans two splits."""
    h = int.from_bytes(hashlib.sha256(video_uid.encode()).digest()[:8], "big") / 2**64
    return "val" if h < val_fraction else "train"


def _loc(loc: tuple) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc)


def _first_error(e: ValidationError) -> tuple[str, str]:
    err = e.errors(include_url=False)[0]
    return _loc(tuple(err["loc"])), f"{err['msg']} (got {describe(err.get('input'))})"


@dataclass(frozen=True)
class RejectedAction:
    """An action the rules rejected, as it was read: its keyframes (numbers and boxes as annotated, in source
    pixels) and the video they would be decoded from, so that its frames can be looked at (`mpi-data export`)."""

    reject: dict  # its reject row, the `model_dump(mode="json")` of a `Reject`
    keyframes: dict[str, KeyFrame]  # slot (init, trans, final) -> the keyframe, for the slots the action has
    videos: str  # the video kind the frame numbers are read in: "clips" or "full_scale"
    video_file: str  # under ROOT
    fps: float


class Ego4DReader:
    """Reads annotation files one after another, keeping duplicate-uid state and counts across them."""

    def __init__(self, cfg: IngestConfig, selected: frozenset[str] | None = None,
                 on_reject: Callable[[RejectedAction], None] | None = None):
        """`selected`: the units to read (`select.choose`: clip uids, or video uids with videos full_scale); the
        actions of any other are skipped, neither read nor rejected. None: all. `on_reject` is called with every
        action the rules reject (not with the rejects given while parsing, which have no keyframes)."""
        self.cfg = cfg
        self.selected = selected
        self.on_reject = on_reject
        self.root = location(cfg.root)
        self.stats = ReadStats()
        self.sources: list[SourceFile] = []
        self._metadata: dict[str, VideoInfo] | None = None
        self._history = History()  # the accepted ids and frames the last rules look at
        self._video_files: dict[tuple[str, str, str], str | None] = {}  # (version, kind, uid) -> `find_video`

    # ---- files -------------------------------------------------------------------------------------------------
    def read(self, path: Path, progress=None) -> Iterator[TripletRecord | Reject]:
        """Yield a record or a reject for every item of one annotation file. `progress(bytes_read)` is optional."""
        for accepted, row in self.read_rows(path, progress):
            yield TripletRecord.model_validate(row) if accepted else Reject.model_validate(row)

    def read_rows(self, path: Path, progress=None) -> Iterator[tuple[bool, dict]]:
        """`(True, record row)` or `(False, reject row)` for every item of one annotation file, each row what
        `model_dump(mode="json")` of its `TripletRecord` / `Reject` gives."""
        path = location(path)
        layout.check_file(path)  # a FIFO or a device is named, never opened
        if not path.is_file():
            raise AnnotationError(path, "", "file not found")
        head = layout.read_head(path)
        fmt = {"videos": "v2", "clips": "v1"}.get(head.list_key or "")
        if fmt is None:
            layout.detect_format(path)  # raises with the reason
        rel = self._rel(path)
        split = None
        if fmt == "v1":
            split = head.scalars.get("split")
            if split not in ("train", "val"):
                guess = "val" if "_val" in path.name else "train" if "_train" in path.name else None
                if guess is None:
                    raise AnnotationError(path, "split", f"v1 file without a train/val split (got {describe(split)})")
                split = guess
        done = 0  # rows read by cutting
        with path.open("rb") as f:
            reader = layout.HashingReader(f)
            try:
                for raw in layout.split_rows(reader, head.list_key):
                    jp = f"{head.list_key}[{done}]"
                    yield from self._row(rel, jp, raw, fmt, split)
                    done += 1
                    if progress is not None:
                        progress(reader.bytes_read)
            except layout.Irregular:
                reader = None
        if reader is None:
            reader = yield from self._parse_file(path, rel, head.list_key, fmt, split, done, progress)
        dataset = "ego4d-fho-v2" if fmt == "v2" else "ego4d-fho-v1"
        self.sources.append(
            SourceFile(rel, fmt, dataset, reader.sha256.hexdigest(), reader.bytes_read,
                       _str(head.scalars.get("version")), _str(head.scalars.get("date")), split)
        )

    def _row(self, rel: str, jp: str, raw: bytes, fmt: str, split: str | None) -> Iterator[tuple[bool, dict]]:
        """The items of one row cut from the file: typed in one call when it decodes, else through the models."""
        if not raw.isascii():
            try:
                raw.decode()  # msgspec does not check the text of keys it skips
            except UnicodeDecodeError:
                raise layout.Irregular from None
        row = None
        if not _risky_number(raw):
            try:
                row = (structs.V2_ROW if fmt == "v2" else structs.V1_ROW).decode(raw)
            except msgspec.ValidationError:
                pass
            except msgspec.DecodeError:
                raise layout.Irregular from None
        if row is None:
            try:
                row = next(ijson.items(io.BytesIO(raw), "", use_float=True))
            except layout.PARSE_ERRORS:
                raise layout.Irregular from None
        if fmt == "v2":
            yield from self._v2_video(rel, jp, row)
        else:
            yield from self._v1_clip(rel, jp, row, split)

    def _parse_file(self, path: Path, rel: str, list_key: str, fmt: str, split: str | None, skip: int, progress):
        """Read the file with ijson, from row `skip` on (the rows before it were read by cutting); returns the
        hashing reader once the whole file is read."""
        with path.open("rb") as f:
            reader = layout.HashingReader(f)
            rows = ijson.items(reader, f"{list_key}.item", use_float=True)
            index = -1
            try:
                for index, row in enumerate(rows):
                    if index < skip:
                        continue
                    jp = f"{list_key}[{index}]"
                    if fmt == "v2":
                        yield from self._v2_video(rel, jp, row)
                    else:
                        yield from self._v1_clip(rel, jp, row, split)
                    if progress is not None:
                        progress(reader.bytes_read)
                while reader.read(1 << 20):  # hash any bytes past the array
                    pass
            except layout.PARSE_ERRORS as e:
                where = f"{list_key}[{index + 1}]"
                last = f"after {list_key}[{index}], " if index >= 0 else ""
                raise AnnotationError(path, where, layout.parse_failure(e, last)) from e  # the long form for --debug
        return reader

    def _rel(self, path: Path) -> str:
        return layout.annotation_name(resolved(path), resolved(self.root))

    # ---- v2 ------------------------------------------------------------------------------------------------------
    def _left_out(self, row: object, key: str) -> bool:
        """Whether a selection leaves this row out, by its uid under `key`; a row whose uid cannot be read is kept
        (it is read and decided, so it is never lost)."""
        if self.selected is None:
            return False
        uid = getattr(row, key, None) if not isinstance(row, dict) else row.get(key)
        return isinstance(uid, str) and uid not in self.selected

    def _v2_video(self, rel: str, jp: str, row: object) -> Iterator[tuple[bool, dict]]:
        """One `videos[]` row: a `structs.Video` (typed, valid) or the parsed JSON, validated level by level."""
        base = {"dataset": "ego4d-fho-v2", "annotation_file": rel}
        if self.cfg.unit == "video" and self._left_out(row, "video_uid"):
            return
        if isinstance(row, structs.Video):
            video = row
        else:
            try:
                video = Video.model_validate(row)
            except ValidationError as e:
                yield from self._schema_error(rel, jp, e, base, _count_actions(row))
                return
        md = video.video_metadata
        info = VideoInfo(md.fps, md.width, md.height, md.num_frames) if md else VideoInfo(None, None, None, None)
        if None in (info.fps, info.width, info.height, info.num_frames) or self._has_meta():
            info = _merge(info, self._meta().get(video.video_uid))
        split = v2_split(video.video_uid, self.cfg.val_fraction)
        for i, irow in enumerate(video.annotated_intervals):
            ijp = f"{jp}.annotated_intervals[{i}]"
            if self.cfg.unit == "clip" and self._left_out(irow, "clip_uid"):
                continue
            if isinstance(irow, structs.Interval):
                interval = irow
            else:
                try:
                    interval = Interval.model_validate(irow)
                except ValidationError as e:
                    yield from self._schema_error(rel, ijp, e, {**base, "video_uid": video.video_uid},
                                                  _count_actions(irow, "narrated_actions"))
                    continue
            ibase = {**base, "video_uid": video.video_uid, "clip_uid": interval.clip_uid}
            if interval.redacted or not interval.narrated_actions:
                if interval.redacted:
                    n = max(1, len(interval.narrated_actions))
                    for _ in range(n):
                        yield self._reject(R.redacted_interval, "interval is redacted (test split): actions withheld",
                                           json_path=ijp, **ibase)
                continue
            unsafe = next((f"{name} {describe(value)} {problem}"
                           for name, value in (("video_uid", video.video_uid), ("clip_uid", interval.clip_uid))
                           if (problem := layout.uid_problem(value))), None)
            for k, arow in enumerate(interval.narrated_actions):
                ajp = f"{ijp}.narrated_actions[{k}]"
                yield self._v2_action(rel, ajp, video.video_uid, interval, info, split, arow, ibase, unsafe)

    def _v2_action(self, rel, ajp, video_uid, interval, info, split, arow, ibase, unsafe) -> tuple[bool, dict]:
        """One action; `unsafe` says why its video or clip uid cannot name a file (checked once per interval)."""
        typed = isinstance(arow, structs.NarratedAction)
        uid = arow.uid if typed else arow.get("uid") if isinstance(arow, dict) else None
        uid = uid if isinstance(uid, str) else None
        if unsafe:
            return self._reject(R.unsafe_id, unsafe, json_path=ajp, action_uid=uid, **ibase)
        if typed:
            a = arow
        else:
            try:
                a = NarratedAction.model_validate(arow)
            except ValidationError as e:
                where, msg = _first_error(e)
                if not self.cfg.keep_going:
                    raise AnnotationError(rel, ajp + where, msg) from None
                return self._reject(R.schema_error, f"{ajp + where}: {msg}", json_path=ajp, action_uid=uid, **ibase)
        rejected = (a.reject_reason or "") if a.is_rejected else None
        invalid = "is_invalid_annotation" if a.is_invalid_annotation else None if a.is_valid_action else \
            "is_valid_action false"
        missing = None
        if not a.frames:
            cf = "critical_frames set" if a.critical_frames else "critical_frames null"
            missing = f"frames is {'empty' if a.frames == [] else 'null'} ({cf}, stage {a.stage})"
        c = Candidate(
            version="v2", annotation_file=rel, json_path=ajp, video_uid=video_uid, clip_uid=interval.clip_uid,
            clip_id=_str(interval.clip_id), action_uid=a.uid, interval_offset=interval.clip_parent_start_frame,
            clip_end=interval.clip_parent_end_frame, info=info, split=split, narration=a.narration_text,
            verb=a.structured_verb, freeform_verb=a.freeform_verb, annotators_rejected=rejected,
            invalid_flag=invalid, frames_missing=missing,
        )
        first = {}  # frame type -> its first entry
        for fr in a.frames or ():
            c.offsets.append((fr.frame_type, fr.frame_number - fr.clip_frame_number))
            first.setdefault(fr.frame_type, fr)
        for slot, ftype in KEYFRAME_TYPES.items():
            fr = first.get(ftype)
            if fr is not None:
                c.keyframes[slot] = KeyFrame(fr.frame_number, fr.clip_frame_number, fr.boxes or [])
        return self._decide(c)

    # ---- v1 ------------------------------------------------------------------------------------------------------
    def _v1_clip(self, rel: str, jp: str, row: object, split: str) -> Iterator[tuple[bool, dict]]:
        """One `clips[]` row: a `structs.V1Clip` (typed, valid) or the parsed JSON."""
        base = {"dataset": "ego4d-fho-v1", "annotation_file": rel}
        if self._left_out(row, f"{self.cfg.unit}_uid"):
            return
        typed = isinstance(row, structs.V1Clip)
        if typed or isinstance(row, dict):
            for key in ("video_uid", "clip_uid"):
                v = getattr(row, key) if typed else row.get(key)
                problem = layout.uid_problem(v) if isinstance(v, str) else None
                if problem:
                    yield self._reject(R.unsafe_id, f"{key} {describe(v)} {problem}", json_path=jp, **base)
                    return
        if typed:
            c = row
        else:
            try:
                c = V1Clip.model_validate(row)
            except ValidationError as e:
                yield from self._schema_error(rel, jp, e, base, 1)
                return
        pnr = c.pnr_frame.clip_frame_number if c.pnr_frame else "none"
        md = self._meta().get(c.video_uid) or VideoInfo(None, None, None, None)
        sized = next((f for f in (c.pnr_frame, c.post_frame, c.pre_frame) if f and f.width and f.height), None)
        info = VideoInfo(md.fps, sized.width if sized else md.width, sized.height if sized else md.height,
                         md.num_frames, md.redacted)
        cand = Candidate(
            version="v1", annotation_file=rel, json_path=jp, video_uid=c.video_uid, clip_uid=c.clip_uid,
            clip_id=_str(c.clip_id), action_uid=f"{c.clip_uid}@{pnr}", interval_offset=c.clip_parent_start_frame,
            clip_end=c.clip_parent_end_frame, info=info, split=split,
        )
        for slot, ftype in KEYFRAME_TYPES.items():
            fr = getattr(c, ftype)
            if fr is not None:
                cand.keyframes[slot] = KeyFrame(fr.frame_number, fr.clip_frame_number, list(fr.bbox or []))
                cand.offsets.append((ftype, fr.frame_number - fr.clip_frame_number))
        yield self._decide(cand)

    # ---- the rules, then the record ----------------------------------------------------------------------------
    def _decide(self, c: Candidate) -> tuple[bool, dict]:
        """The candidate through `rules.RULES`: its reject row, or its record row. Warnings count either way."""
        rejection = decide(c, self._history)
        self.stats.warnings.update(c.warnings)
        if rejection is not None:
            row = self._reject(rejection.reason, rejection.detail, dataset=c.dataset,
                               annotation_file=c.annotation_file, json_path=c.json_path, video_uid=c.video_uid,
                               clip_uid=c.clip_uid, action_uid=c.action_uid)
            if self.on_reject is not None:
                kind, video_file = self._source(c)
                fps = float(c.info.fps or c.fps)
                self.on_reject(RejectedAction(row[1], dict(c.keyframes), kind, video_file, fps))
            return row
        caption, actor = clean_narration(c.narration)
        kind, video_file = self._source(c)
        w, h = c.info.width, c.info.height
        record = {
            "schema_version": SCHEMA_VERSION,
            "sample_id": c.sample_id,
            "split": c.split,
            "source": {
                "dataset": c.dataset, "annotation_file": c.annotation_file, "video_uid": c.video_uid,
                "clip_uid": c.clip_uid, "clip_id": c.clip_id, "action_uid": c.action_uid, "videos": kind,
                "video_file": video_file, "clip_offset": c.offset,
                "fps": float(c.fps), "width": w, "height": h,
            },
            **c.frames,
            "text": {
                "narration": text(c.narration), "caption": caption, "caption_source": "human" if caption else None,
                "human_caption": caption, "auto_caption": None, "auto_caption_source": None, "actor": actor,
                "verb": text(c.verb or c.freeform_verb),
                "verb_readable": readable(c.verb) or readable(c.freeform_verb),
                "noun": c.target["noun"], "noun_readable": c.target["noun_readable"],
            },
            "geometry": {"crop": [0, 0, w, h], "size": [w, h], "rotation": 0},
            "notes": c.notes,
        }
        self.stats.items_read += 1
        self.stats.accepted += 1
        return True, record

    # ---- helpers -------------------------------------------------------------------------------------------------
    def _reject(self, reason: RejectReason, detail: str, **fields) -> tuple[bool, dict]:
        self.stats.items_read += 1
        self.stats.rejected[reason.value] += 1
        row = {"reason": reason.value, "detail": detail, **_REJECT_DEFAULTS, **fields}
        return False, row

    def _schema_error(self, rel, jp, e: ValidationError, base: dict, count: int) -> Iterator[tuple[bool, dict]]:
        where, msg = _first_error(e)
        if not self.cfg.keep_going:
            raise AnnotationError(rel, jp + where, msg)
        for _ in range(count):
            yield self._reject(R.schema_error, f"{jp + where}: {msg}", json_path=jp, **base)

    def _source(self, c: Candidate) -> tuple[str, str]:
        """Which file a sample is decoded from: (kind, path under ROOT). With videos auto, the clip where its file
        is under ROOT, else the full-scale video (whose frame_number shows the same picture)."""
        kind = self.cfg.videos
        if kind == "auto":
            clip = self._find_video(c.version, "clips", c.clip_uid)
            if clip is not None:
                return "clips", clip
            kind = "full_scale"
        uid = c.clip_uid if kind == "clips" else c.video_uid
        # a video not under ROOT keeps the path it would have: the frame stage rejects it as video_missing
        return kind, self._find_video(c.version, kind, uid) or layout.video_path(c.version, kind, uid)

    def _find_video(self, version: str, kind: str, uid: str) -> str | None:
        key = (version, kind, uid)
        if key not in self._video_files:
            self._video_files[key] = layout.find_video(self.root, version, kind, uid)
        return self._video_files[key]

    def _has_meta(self) -> bool:
        """Whether ROOT has `ego4d.json` (read once, for the redacted stretches, when it is there)."""
        if self._metadata is None and not (self.root / layout.METADATA).exists():
            self._metadata = {}
        return bool(self._meta())

    def _meta(self) -> dict[str, VideoInfo]:
        if self._metadata is None:
            self._metadata = layout.read_metadata(self.root)
        return self._metadata


_REJECT_DEFAULTS = {"video_uid": None, "clip_uid": None, "action_uid": None, "sample_id": None}


def _risky_number(raw: bytes) -> bool:
    digits = raw.translate(_ZEROS)
    if _LONG_DIGITS in digits:
        return True
    for exponent in (b"e000", b"e+000"):  # found by a fast substring search, then looked at in a window
        at = digits.find(exponent)
        while at >= 0:
            if _EXPONENT_TOKEN.search(digits, max(0, at - 40), at + 64):
                return True
            at = digits.find(exponent, at + 1)
    return False


def _merge(a: VideoInfo, b: VideoInfo | None) -> VideoInfo:
    if b is None:
        return a
    return VideoInfo(a.fps or b.fps, a.width or b.width, a.height or b.height,
                     a.num_frames if a.num_frames is not None else b.num_frames, a.redacted or b.redacted)


def _count_actions(row: object, key: str = "annotated_intervals") -> int:
    """How many actions a malformed container holds, so each is accounted for (at least the container itself)."""
    if not isinstance(row, dict) or not isinstance(row.get(key), list):
        return 1
    if key == "narrated_actions":
        return max(1, len(row[key]))
    n = 0
    for iv in row[key]:
        n += _count_actions(iv, "narrated_actions") if isinstance(iv, dict) else 1
    return max(1, n)


def _str(v: object) -> str | None:
    return None if v is None else str(v)
