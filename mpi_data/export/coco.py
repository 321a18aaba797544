"""`mpi-data export OUT DEST --format coco`: one COCO detection file per split and frame role, with its images.

    DEST/{split}/{role}/labels.json      COCO: info, licenses, categories, images, annotations
    DEST/{split}/{role}/data/{sample_id}.jpg

for role in init, trans, final: FiftyOne's `COCODetectionDataset` layout, so each folder also loads with
`fo.Dataset.from_dir(folder, dataset_type=fo.types.COCODetectionDataset)`. Categories are the box roles
(`left_hand`, `right_hand`, `object_of_change`, `tool`). A box is exactly a stored box, `bbox = [x0, y0, x1 - x0,
y1 - y0]` in the stored image's pixels; the extra keys COCO leaves to the user carry the rest: an annotation its
noun, instance number, visible fraction and source (`human` or `auto:<detector>`, with the detector's `score`), an
image its sample id, split, role, source video, frame numbers and every text field of the record (caption,
narration, verb, noun, and an autolabel build's human and auto captions).

Shards are read one at a time and each entry is written as it comes (`CocoWriter`), so memory does not grow with the
build; a labels file appears under its name only when complete.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from mpi_data import __version__
from mpi_data.export.build import coco_box, image_suffix, open_build
from mpi_data.export.config import ExportError
from mpi_data.io import commit, temp_path
from mpi_data.records import FRAME_SLOTS, TripletRecord

BOX_ROLES = ("left_hand", "right_hand", "object_of_change", "tool")
CATEGORIES = [{"id": i, "name": name, "supercategory": "hand" if name.endswith("_hand") else "object"}
              for i, name in enumerate(BOX_ROLES, start=1)]
CATEGORY_ID = {c["name"]: c["id"] for c in CATEGORIES}
LABELS = "labels.json"
DATA = "data"


class CocoWriter:
    """One COCO file written as its images come: the images and annotations go to two hidden part files beside
    it, and `close` joins them under the final name (temporary name, fsync, rename)."""

    def __init__(self, path: Path, info: dict):
        self.path, self.info = Path(path), info
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._parts = [self.path.with_name(f".{self.path.name}.{what}") for what in ("images", "annotations")]
        self._files = [open(p, "w") for p in self._parts]
        self.images = self.annotations = 0

    def add(self, image: dict, annotations: list[dict]) -> int:
        """Add an image (without its id) and its annotations (without theirs); returns the image's id."""
        self.images += 1
        self._write(0, self.images == 1, {"id": self.images, **image})
        for a in annotations:
            self.annotations += 1
            self._write(1, self.annotations == 1, {"id": self.annotations, "image_id": self.images, **a})
        return self.images

    def _write(self, which: int, first: bool, entry: dict) -> None:
        self._files[which].write(("" if first else ",\n") + json.dumps(entry, ensure_ascii=False))

    def close(self) -> None:
        for f in self._files:
            f.close()
        tmp = temp_path(self.path)
        try:
            with open(tmp, "w") as out:
                out.write(json.dumps({"info": self.info, "licenses": [], "categories": CATEGORIES})[:-1])
                for key, part in zip(("images", "annotations"), self._parts):
                    out.write(f', "{key}": [\n')
                    with open(part) as f:
                        shutil.copyfileobj(f, out)
                    out.write("\n]")
                out.write("}\n")
            commit(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)
            for p in self._parts:
                p.unlink(missing_ok=True)

    def abort(self) -> None:
        for f in self._files:
            f.close()
        for p in self._parts:
            p.unlink(missing_ok=True)


def coco_image(rec: TripletRecord, slot: str, file_name: str) -> dict:
    """The image entry of one frame of a record: COCO's keys, then the record's own."""
    frame = rec.frames()[slot]
    w, h = rec.geometry.size
    s = rec.source
    return {"file_name": file_name, "width": w, "height": h, "sample_id": rec.sample_id, "split": rec.split,
            "frame_role": slot, "video_uid": s.video_uid, "clip_uid": s.clip_uid, "action_uid": s.action_uid,
            "video_file": s.video_file, "videos": s.videos, "video_frame": frame.video_frame,
            "clip_frame": frame.clip_frame, **rec.text.model_dump(mode="json")}


def coco_annotations(rec: TripletRecord, slot: str) -> list[dict]:
    """The annotation entries (without ids) of every stored box of one frame of a record."""
    out = []
    for b in rec.frames()[slot].boxes:
        bbox = coco_box(b)
        entry = {"category_id": CATEGORY_ID[b.object_type], "bbox": bbox, "area": bbox[2] * bbox[3], "iscrowd": 0,
                 "noun": b.noun, "noun_readable": b.noun_readable, "instance_number": b.instance_number,
                 "visible": b.visible, "source": b.source}
        if b.score is not None:
            entry["score"] = b.score
        out.append(entry)
    return out


@dataclass
class CocoResult:
    dest: Path
    files: dict[str, dict[str, int]] = field(default_factory=dict)  # "split/role" -> {images, annotations}
    samples: int = 0
    seconds: float = 0.0


def _claim(dest: Path, splits: list[str], overwrite: bool) -> None:
    """DEST must be absent or empty; with `overwrite`, the split folders an export writes are removed first (and
    nothing else)."""
    if dest.exists() and not dest.is_dir():
        raise ExportError(f"{dest} is a file: give a folder for the COCO files")
    if dest.is_dir() and any(dest.iterdir()):
        if not overwrite:
            raise ExportError(f"{dest} is not empty: give an empty or new folder, or --overwrite to replace the "
                              "split folders an export writes there")
        for split in splits:
            for slot in FRAME_SLOTS:
                folder = dest / split / slot
                if (folder / LABELS).is_file() or (folder / DATA).is_dir():
                    shutil.rmtree(folder)


def export_coco(out: Path | str, dest: Path, overwrite: bool = False, progress=None) -> CocoResult:
    """Write DEST's COCO files and images from the build OUT (see the module docstring)."""
    start = time.perf_counter()
    build = open_build(out)
    dest = Path(dest)
    _claim(dest, build.splits(), overwrite)
    info = {"description": "mpi-data build, {split} split, {role} frames", "version": __version__,
            "contributor": f"mpi-data {__version__}", "index_sha256": build.index_sha256}
    writers: dict[tuple[str, str], CocoWriter] = {}
    result = CocoResult(dest)
    done = 0
    try:
        for entry, samples in build.read():
            for rec, images in samples:
                for slot in FRAME_SLOTS:
                    key = (rec.split, slot)
                    if key not in writers:
                        text = info["description"].format(split=rec.split, role=slot)
                        writers[key] = CocoWriter(dest / rec.split / slot / LABELS, {**info, "description": text})
                    name = f"{rec.sample_id}{image_suffix(images[slot])}"
                    path = dest / rec.split / slot / DATA / name
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_bytes(images[slot])
                    writers[key].add(coco_image(rec, slot, name), coco_annotations(rec, slot))
                done += 1
            if progress is not None:
                progress("coco", done, build.samples)
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    for (split, slot), w in sorted(writers.items()):
        w.close()
        result.files[f"{split}/{slot}"] = {"images": w.images, "annotations": w.annotations}
    result.samples = done
    result.seconds = time.perf_counter() - start
    return result
