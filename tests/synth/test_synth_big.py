from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from mpi_data.synth import write_big_fho_main

TOP = {"version", "date", "description", "metadata", "videos"}
INTERVAL = {"clip_id", "clip_uid", "start_sec", "end_sec", "start_frame", "end_frame", "clip_parent_start_sec",
            "clip_parent_end_sec", "clip_parent_start_frame", "clip_parent_end_frame", "redacted", "narrated_actions"}
ACTION = {"warnings", "uid", "start_sec", "end_sec", "start_frame", "end_frame", "is_valid_action", "is_partial",
          "clip_start_sec", "clip_end_sec", "clip_start_frame", "clip_end_frame", "narration_timestamp_sec",
          "clip_narration_timestamp_sec", "narration_text", "narration_annotation_uid", "structured_verb",
          "freeform_verb", "state_transition", "critical_frames", "clip_critical_frames", "frames", "is_rejected",
          "is_invalid_annotation", "reject_reason", "stage"}
FRAME = {"frame_number", "clip_frame_number", "frame_type", "boxes", "_pre_boxes", "_post_boxes"}
BOX = {"object_type", "structured_noun", "freeform_noun", "instance_number", "unsure_noun", "_structured_noun",
       "_freeform_noun", "bbox"}


def test_big_file_schema_counts_and_edge_cases(tmp_path: Path) -> None:
    path = tmp_path / "v2/annotations/fho_main.json"
    write_big_fho_main(path, 1500, seed=3)
    doc = json.loads(path.read_text())
    assert set(doc) == TOP
    intervals = [iv for v in doc["videos"] for iv in v["annotated_intervals"]]
    actions = [a for iv in intervals for a in iv["narrated_actions"]]
    assert len(actions) == 1500
    per_interval = [len(iv["narrated_actions"]) for iv in intervals if not iv["redacted"]]
    assert 60 <= sum(per_interval) / len(per_interval) <= 130
    assert any(iv["redacted"] and not iv["narrated_actions"] for iv in intervals)
    for iv in intervals:
        assert set(iv) == INTERVAL
        off = iv["clip_parent_start_frame"]
        for a in iv["narrated_actions"]:
            assert set(a) == ACTION
            for f in a["frames"] or ():
                assert set(f) == FRAME and f["frame_number"] - f["clip_frame_number"] == off
                assert 2 <= len(f["boxes"]) <= 5
                for b in f["boxes"]:
                    assert set(b) == BOX
    kinds = Counter(
        ("rejected" if a["is_rejected"] else "no_frames" if a["frames"] is None else
         "no_contact" if "contact_frame" not in a["critical_frames"] else "full")
        for a in actions
    )
    assert kinds["rejected"] and kinds["no_frames"] and kinds["no_contact"] and kinds["full"] > 1200
    rejected = [a for a in actions if a["is_rejected"]]
    assert all(a["critical_frames"] is None and a["clip_critical_frames"] is None for a in rejected)
    assert max(Counter(a["uid"] for a in actions).values()) == 2
    xs = [b["bbox"]["x"] for a in actions for f in a["frames"] or () for b in f["boxes"]]
    assert min(xs) < 0 and any(x % 1 for x in xs)
    assert any(a["narration_text"].startswith("#O ") for a in actions)


def test_big_file_is_deterministic(tmp_path: Path) -> None:
    write_big_fho_main(tmp_path / "a.json", 300, seed=1)
    write_big_fho_main(tmp_path / "b.json", 300, seed=1)
    write_big_fho_main(tmp_path / "c.json", 300, seed=2)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert (tmp_path / "a.json").read_bytes() != (tmp_path / "c.json").read_bytes()
    write_big_fho_main(tmp_path / "z.json", 0)
    assert json.loads((tmp_path / "z.json").read_text())["videos"]
