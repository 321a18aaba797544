"""`mpi-data export OUT DEST --format coco`: every file read by pycocotools equals the build's Parquet rows."""

from __future__ import annotations

import json

import pytest
from pycocotools.coco import COCO

from mpi_data.export.build import coco_box, pixel_box, relative_box
from mpi_data.export.coco import BOX_ROLES, export_coco
from mpi_data.export.config import ExportError
from mpi_data.records import Box
from tests.cli_run import cli_here
from tests.export.conftest import parquet_rows

SLOTS = ("init", "trans", "final")


def test_coco_files_read_by_pycocotools_equal_the_parquet_rows(builds, tmp_path):
    out = builds("clips")
    rows = parquet_rows(out)
    res = cli_here(["export", str(out), str(tmp_path / "coco"), "--format", "coco"])
    assert res.returncode == 0, res.stderr
    splits = sorted({r["split"] for r in rows.values()})
    assert splits == ["train", "val"]
    assert sorted(p.relative_to(tmp_path / "coco").as_posix() for p in (tmp_path / "coco").glob("*/*/labels.json")) \
        == [f"{split}/{slot}/labels.json" for split in splits for slot in sorted(SLOTS)]
    boxes_seen = 0
    for split in splits:
        for slot in SLOTS:
            folder = tmp_path / "coco" / split / slot
            coco = COCO(str(folder / "labels.json"))
            assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == list(BOX_ROLES)
            images = coco.loadImgs(coco.getImgIds())
            assert sorted(i["sample_id"] for i in images) == sorted(k for k, r in rows.items() if r["split"] == split)
            for image in images:
                row = rows[image["sample_id"]]
                assert (image["width"], image["height"]) == tuple(row["geometry"]["size"])
                assert image["caption"] == row["text"]["caption"] and image["noun"] == row["text"]["noun"]
                assert image["video_frame"] == row[slot]["video_frame"] and image["frame_role"] == slot
                # the image file is the stored image, byte for byte
                assert (folder / "data" / image["file_name"]).read_bytes() == row[f"{slot}_image"]["bytes"]
                anns = coco.loadAnns(coco.getAnnIds(imgIds=[image["id"]]))
                stored = row[slot]["boxes"]
                assert len(anns) == len(stored)
                got = sorted((coco.cats[a["category_id"]]["name"], *a["bbox"], a["noun"]) for a in anns)
                want = sorted((b["object_type"], b["x0"], b["y0"], b["x1"] - b["x0"], b["y1"] - b["y0"], b["noun"])
                              for b in stored)
                assert got == want  # exactly: the stored floats, in the stored image's pixels
                boxes_seen += len(anns)
    assert boxes_seen == sum(len(r[s]["boxes"]) for r in rows.values() for s in SLOTS) > 0


def test_a_test_of_equal_boxes_can_fail(builds, tmp_path):
    """The comparison above sees a box moved by a thousandth of a pixel."""
    out = builds("clips")
    export_coco(out, tmp_path / "coco")
    path = tmp_path / "coco" / "val" / "trans" / "labels.json"
    data = json.loads(path.read_text())
    data["annotations"][0]["bbox"][0] += 1e-3
    path.write_text(json.dumps(data))
    coco = COCO(str(path))
    rows = parquet_rows(out)
    a = coco.anns[1]
    row = rows[coco.imgs[a["image_id"]]["sample_id"]]
    assert not any(a["bbox"] == [b["x0"], b["y0"], b["x1"] - b["x0"], b["y1"] - b["y0"]] for b in row["trans"]["boxes"])


def test_a_destination_that_holds_files_is_refused_unless_overwrite(builds, tmp_path):
    out = builds("clips")
    dest = tmp_path / "coco"
    export_coco(out, dest)
    (dest / "mine.txt").write_text("a user's file")
    with pytest.raises(ExportError, match="not empty"):
        export_coco(out, dest)
    again = export_coco(out, dest, overwrite=True)
    assert (dest / "mine.txt").read_text() == "a user's file" and again.samples == len(parquet_rows(out))
    res = cli_here(["export", str(out), "--format", "coco"])
    assert res.returncode == 1 and "give a folder after OUT" in res.stderr and "\n" not in res.stderr.strip()


def test_box_conversions_round_trip():
    box = Box(object_type="tool", x0=10.25, y0=3.5, x1=100.125, y1=222.75)
    rel = relative_box(box, 224, 224)
    assert all(0 <= v <= 1 for v in rel)
    assert pixel_box(rel, 224, 224) == pytest.approx((box.x0, box.y0, box.x1, box.y1), abs=1e-9)
    assert coco_box(box) == [10.25, 3.5, 89.875, 219.25]
