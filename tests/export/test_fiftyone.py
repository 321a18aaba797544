"""`mpi-data export OUT --format fiftyone`: the dataset read back holds the build's groups, boxes and captions, and
its rejects tagged, with frames decoded exactly where they can be read."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mpi_data.export.build import open_build, pixel_box
from mpi_data.export.rejects import NO_FRAMES, NO_ROOT, reject_frames
from tests.cli_run import cli_here
from tests.export.conftest import NAME, parquet_rows

pytestmark = pytest.mark.xdist_group("fiftyone")  # one database (mongod) per session, shared with the App test
SLOTS = ("init", "trans", "final")


def test_the_dataset_read_back_has_groups_boxes_captions_and_tagged_rejects(fo, exported):
    out, result = exported
    rows = parquet_rows(out)
    ds = fo.load_dataset(NAME)
    assert ds.media_type == "group" and sorted(ds.group_slices) == sorted(SLOTS) and ds.default_group_slice == "trans"
    every = ds.select_group_slices(SLOTS)
    accepted = every.match_tags("rejected", bool=False)
    assert len(accepted) == 3 * len(rows) and result.groups == len(rows)
    groups: dict[str, set[str]] = {}
    for s in accepted:
        row = rows[s.sample_id]
        slot = s.group.name
        groups.setdefault(s.group.id, set()).add((s.sample_id, slot))
        w, h = row["geometry"]["size"]
        assert (s.metadata.width, s.metadata.height) == (w, h)
        assert s.caption == row["text"]["caption"] and s.split == row["split"]
        assert s.narration == row["text"]["narration"] and s.verb == row["text"]["verb_readable"]
        assert s.frame_number == row[slot]["video_frame"] and s.video_file == row["source"]["video_file"]
        assert Path(s.filepath).read_bytes() == row[f"{slot}_image"]["bytes"]
        stored = sorted((b["object_type"], b["x0"], b["y0"], b["x1"], b["y1"]) for b in row[slot]["boxes"])
        back = sorted((d.label, *pixel_box(d.bounding_box, w, h)) for d in s.ground_truth.detections)
        assert len(back) == len(stored)
        for (label, *xy), (want, *wxy) in zip(back, stored):
            assert label == want and xy == pytest.approx(wxy, abs=1e-9)
        assert not ds.has_sample_field("auto_boxes")  # an ingest build: no auto-label fields
    assert len(groups) == len(rows)
    assert all(len(g) == 3 and len({sid for sid, _ in g}) == 1 for g in groups.values())


def test_rejects_are_tagged_with_their_reason_and_frames_decoded_exactly(fo, exported):
    from mpi_data.frames.encode import decode_image
    from mpi_data.synth import read_barcode

    out, result = exported
    rejects = pq.read_table(Path(out) / "rejects.parquet").to_pylist()
    ds = fo.load_dataset(NAME)
    tagged = ds.select_group_slices(SLOTS).match_tags("rejected")
    by_group: dict[str, list] = {}
    for s in tagged:
        by_group.setdefault(s.group.id, []).append(s)
    assert len(by_group) == result.rejected_groups > 0
    assert result.rejected_groups + sum(result.rejects.without.values()) == len(rejects) == result.rejects.total
    shown = set()
    for samples in by_group.values():
        first = samples[0]
        match = [r for r in rejects if r["json_path"] == first.json_path and r["reason"] == first.reject_reason]
        assert len(match) == 1 and first.reject_detail == match[0]["detail"]
        shown.add(first.reject_reason)
        for s in samples:
            img = decode_image(Path(s.filepath).read_bytes())
            if s.reject_reason != "inconsistent_frame_numbers":  # its two frame numbers name different pictures
                assert read_barcode(img) == s.frame_number  # the whole source frame, decoded at its frame number
            assert (s.metadata.width, s.metadata.height) == (img.shape[1], img.shape[0])
            assert s.ground_truth.detections  # boxes as annotated
    without = {reason for reason, _ in result.rejects.without}
    assert without >= {r["reason"] for r in rejects} & {r.value for r in NO_FRAMES}
    assert {"degenerate_box", "target_box_cropped"} & shown  # box rules are what one looks at
    info = ds.info["mpi_data"]
    assert info["rejects"] == len(rejects) and info["rejects_with_frames"] == result.rejected_groups
    assert sum(w["count"] for w in info["rejects_without_frames"]) == len(rejects) - result.rejected_groups


def test_a_second_export_is_up_to_date_and_a_foreign_dataset_is_left_alone(fo, exported, synth):
    out, _ = exported
    res = cli_here(["export", str(out), "--format", "fiftyone", "--name", NAME, "--root", str(synth.root)])
    assert res.returncode == 0 and "already this export of the build" in res.stderr, res.stderr
    from mpi_data.export import FiftyOneExport, export_fiftyone
    from mpi_data.export.config import ExportError

    foreign = fo.Dataset("not-ours", persistent=True, overwrite=True)
    with pytest.raises(ExportError, match="mpi-data did not export it"):
        export_fiftyone(FiftyOneExport(out=str(out), name="not-ours"))
    assert fo.dataset_exists("not-ours") and len(foreign) == 0
    foreign.delete()


def test_without_root_no_reject_carries_frames_and_each_says_why(builds, tmp_path):
    build = open_build(builds("clips"))
    result, samples = reject_frames(build, None)
    assert list(samples) == [] and sum(result.without.values()) == result.total > 0
    assert {why for (reason, why) in result.without if reason not in NO_FRAMES} == {NO_ROOT}
    result, samples = reject_frames(build, tmp_path)  # a root without the build's annotation file
    assert list(samples) == []
    assert any("is not under the root given" in why for _, why in result.without)


def test_an_export_that_needs_fiftyone_without_it_says_so_in_one_line(builds, monkeypatch):
    monkeypatch.setitem(sys.modules, "fiftyone", None)  # import fiftyone raises ImportError
    res = cli_here(["export", str(builds("clips")), "--format", "fiftyone"])
    assert res.returncode == 1
    line = res.stderr.strip()
    assert "\n" not in line and "needs fiftyone" in line and "pip install -e '.[view]'" in line, line


def test_an_autolabel_build_shows_both_captions_and_the_model_boxes(fo, tmp_path):
    from mpi_data.export import FiftyOneExport, export_fiftyone
    from tests.export.autolabelled import build_autolabelled

    out = build_autolabelled(tmp_path / "auto")
    rows = parquet_rows(out)
    result = export_fiftyone(FiftyOneExport(out=str(out), name="auto-build"))
    ds = fo.load_dataset("auto-build")
    assert result.groups == len(rows) and ds.has_sample_field("auto_boxes")
    for s in ds.select_group_slices(SLOTS):
        row = rows[s.sample_id]
        t = row["text"]
        assert (s.human_caption, s.auto_caption, s.auto_caption_source) == (
            t["human_caption"], t["auto_caption"], t["auto_caption_source"])
        boxes = row[s.group.name]["boxes"]
        human = [b for b in boxes if b["source"] == "human"]
        auto = [b for b in boxes if b["source"] != "human"]
        assert len(s.ground_truth.detections) == len(human) and len(s.auto_boxes.detections) == len(auto)
        assert sorted(d.confidence for d in s.auto_boxes.detections) == sorted(b["score"] for b in auto)
    assert json.loads((out / "index.json").read_text())["lineage"]
    assert np.isfinite(result.rate)
