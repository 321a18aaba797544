"""Zero-shot boxes: a tiny random OWL-ViT fills missing and mostly-cropped object boxes, with provenance, inside
the stored image; human boxes stay; a changed threshold reuses the cached detections."""

from __future__ import annotations

import io

import numpy as np
import torch
from PIL import Image

from mpi_data.autolabel import AutolabelConfig, autolabel
from mpi_data.autolabel.boxes import BoxDetector, BoxRequest, box_slots_to_fill, clamp_box
from mpi_data.records import TripletRecord
from mpi_data.shards.tables import read_records
from mpi_data.shards.validate import validate
from tests.autolabel.dataset import LOW_VISIBLE, NO_NOUN, SIZE, N, make_sample


def test_boxes_land_in_the_schema_with_provenance(source, tiny_detector, tmp_path):
    out = tmp_path / "out"
    cfg = AutolabelConfig(src=source, out=out, fraction=0.0, boxes=True, detector=str(tiny_detector),
                          box_threshold=0.5, device="cpu", batch_size=8)
    r = autolabel(cfg)
    assert r.caption_targets == 0 and r.caption_source is None and r.box_source == "auto:tiny-owlvit"
    assert r.box_targets == N + 1  # every init frame, and the mostly cropped final box of one sample
    assert r.boxes_written + len(r.failures) == r.box_targets and r.boxes_written >= N - 3
    assert any(f.sample_id == f"v2_s{NO_NOUN:03d}" and f.reason == "no_noun" and f.slot == "init"
               for f in r.failures)
    report = validate(out)
    assert report.ok, dict(report.errors)
    parent = {x.sample_id: x for x in read_records(source / "manifest.parquet", TripletRecord)}
    scores = []
    for rec in read_records(out / "manifest.parquet", TripletRecord):
        old = parent[rec.sample_id]
        assert rec.text == old.text
        for slot, frame in rec.frames().items():
            before = old.frames()[slot].boxes
            assert frame.boxes[: len(before)] == before  # human boxes kept, in order
            for b in frame.boxes[len(before):]:
                assert b.source == "auto:tiny-owlvit" and b.object_type == "object_of_change"
                assert b.noun == "cup" and b.visible == 1.0 and 0.5 <= b.score <= 1.0
                assert 0 <= b.x0 < b.x1 <= SIZE and 0 <= b.y0 < b.y1 <= SIZE
                scores.append(b.score)
                assert slot == "init" or (slot == "final" and rec.sample_id == f"v2_s{LOW_VISIBLE:03d}")

    # a stricter threshold: the same cached detections, fewer boxes, the rest recorded as no_detection
    cut = sorted(scores)[len(scores) // 2]
    r2 = autolabel(cfg.model_copy(update={"box_threshold": cut + 1e-6, "overwrite": True}))
    assert r2.computed == 0 and r2.cached == r.computed
    assert r2.boxes_written == sum(s > cut + 1e-6 for s in scores) < r.boxes_written
    assert r2.box_failures_by_reason["no_detection"] > r.box_failures_by_reason.get("no_detection", 0)
    assert validate(out).ok


def test_which_frames_get_boxes():
    low = make_sample(LOW_VISIBLE, "train").record
    assert box_slots_to_fill(low, ["init", "trans", "final"], 0.5) == ["init", "final"]
    assert box_slots_to_fill(low, ["trans", "final"], 0.2) == []
    assert clamp_box((-5, 10, 80, 70), 64, 64) == (0.0, 10.0, 64.0, 64.0)
    assert clamp_box((70, 10, 90, 20), 64, 64) is None  # wholly outside: no area left


class _Out(dict):
    __getattr__ = dict.__getitem__


class _FixedBoxModel:
    """Predicts one normalised box (cx, cy, w, h) = (0.5, 0.5, 0.5, 0.5) with a high score, for any input."""

    dtype = torch.float32

    def __call__(self, **inputs):
        n = inputs["pixel_values"].shape[0]
        logits = torch.full((n, 4, 1), -10.0)
        logits[:, 2, 0] = 5.0
        boxes = torch.tensor([[0.5, 0.5, 0.5, 0.5]]).repeat(n, 4, 1)
        return _Out(logits=logits, pred_boxes=boxes)


def test_boxes_are_in_stored_image_pixels(tiny_detector):
    det = BoxDetector(str(tiny_detector), device="cpu")
    det.model = _FixedBoxModel()
    buf = io.BytesIO()
    Image.fromarray(np.zeros((64, 96, 3), np.uint8)).save(buf, format="PNG")  # 96 wide, 64 high
    req = BoxRequest("s", "init", "a photo of a cup", buf.getvalue())
    [(_, a)] = list(det.stream([req]))
    assert a.box == (24.0, 16.0, 72.0, 48.0) and a.score > 0.99
    det.square = True  # OWLv2: boxes relative to the image padded to a square at the bottom/right
    [(_, a)] = list(det.stream([req]))
    assert a.box == (24.0, 24.0, 72.0, 64.0)
