"""The Ego4D CLI folder layout: where annotations, videos and metadata live, and which file is which format."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Literal

import ijson

V2_MAIN = Path("v2/annotations/fho_main.json")
V1_SCOD = (Path("v1/annotations/fho_scod_train.json"), Path("v1/annotations/fho_scod_val.json"))
METADATA = Path("ego4d.json")
Format = Literal["v2", "v1"]


class AnnotationError(ValueError):
    """A malformed annotation file: names the file and the JSON path of the bad item."""

    def __init__(self, file: Path | str, json_path: str, message: str):
        self.file, self.json_path, self.message = str(file), json_path, message
        where = f" at {json_path}" if json_path else ""
        super().__init__(f"{file}{where}: {message}")


class HashingReader:
    """A binary file wrapper that hashes and counts what the parser reads, so checksums cost no second pass."""

    def __init__(self, f: BinaryIO):
        self._f = f
        self.sha256 = hashlib.sha256()
        self.bytes_read = 0

    def read(self, n: int = -1) -> bytes:
        b = self._f.read(n)
        self.sha256.update(b)
        self.bytes_read += len(b)
        return b


@dataclass
class Head:
    """Top-level scalars of an annotation file and the name of its first list (`videos` or `clips`)."""

    scalars: dict[str, object] = field(default_factory=dict)
    list_key: str | None = None


def read_head(path: Path) -> Head:
    """Read top-level scalars up to the first top-level array without parsing the array."""
    head = Head()
    try:
        with open(path, "rb") as f:
            for prefix, event, value in ijson.parse(f, use_float=True):
                if prefix == "" and event != "map_key" and event != "start_map":
                    if event == "end_map":
                        break
                    raise AnnotationError(path, "", f"top level is a JSON {event.replace('start_', '')}, not an object")
                if "." in prefix or prefix == "":
                    continue
                if event == "start_array" and prefix in ("videos", "clips"):
                    head.list_key = prefix
                    break
                if event in ("string", "number", "boolean", "null"):
                    head.scalars[prefix] = value
    except ijson.JSONError as e:
        raise AnnotationError(path, "", f"not valid JSON: {e}") from None
    return head


def detect_format(path: Path) -> Format:
    head = read_head(path)
    if head.list_key == "videos":
        return "v2"
    if head.list_key == "clips":
        return "v1"
    raise AnnotationError(
        path, "", "neither an FHO v2 file (top-level 'videos' list) nor a v1 SCOD file (top-level 'clips' list)"
    )


def find_annotations(root: Path) -> tuple[list[Path], str | None]:
    """Annotation files under an Ego4D root, and a note on what was chosen when both versions are present."""
    v2 = root / V2_MAIN
    v1 = [root / p for p in V1_SCOD if (root / p).exists()]
    if v2.exists():
        note = None
        if v1:
            note = (
                f"found {V2_MAIN} and v1 SCOD files: reading v2 only (v1 SCOD actions are a subset of v2 FHO); "
                "name files with --annotations to read v1"
            )
        return [v2], note
    if v1:
        return v1, None
    raise FileNotFoundError(
        f"no FHO annotations under {root}: expected {V2_MAIN} or {V1_SCOD[0]} / {V1_SCOD[1]} "
        "(the Ego4D CLI writes them with --datasets annotations --benchmarks FHO), or name files with --annotations"
    )


def is_safe_uid(uid: str) -> bool:
    """A uid is used as a file name under the root: it must not be able to name another folder."""
    return bool(uid) and uid not in (".", "..") and not any(c in uid for c in "/\\\0") and uid.strip() == uid


def video_file(root: Path, version: str, kind: str, uid: str) -> str:
    """Relative path of the video for `uid`: `<version>/<kind>/<uid>.mp4`, else the same under another version."""
    candidates = [f"{version}/{kind}/{uid}.mp4"] + [f"{v}/{kind}/{uid}.mp4" for v in ("v2", "v1") if v != version]
    for c in candidates:
        if (root / c).exists():
            return c
    return candidates[0]


@dataclass(frozen=True)
class VideoInfo:
    fps: float | None
    width: int | None
    height: int | None
    num_frames: int | None


def read_metadata(root: Path) -> dict[str, VideoInfo]:
    """`ego4d.json` video metadata by video uid (empty when the file is absent). Streamed: the file is large."""
    path = root / METADATA
    out: dict[str, VideoInfo] = {}
    if not path.exists():
        return out
    try:
        with open(path, "rb") as f:
            for v in ijson.items(f, "videos.item", use_float=True):
                md = (v or {}).get("video_metadata") or {}
                uid = (v or {}).get("video_uid")
                if isinstance(uid, str) and isinstance(md, dict):
                    out[uid] = VideoInfo(
                        _num(md.get("fps"), float), _num(md.get("width"), int), _num(md.get("height"), int),
                        _num(md.get("num_frames"), int),
                    )
    except ijson.JSONError as e:
        raise AnnotationError(path, "videos", f"not valid JSON: {e}") from None
    return out


def _num(v: object, kind: type) -> float | int | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0:
        return None
    return kind(v)
