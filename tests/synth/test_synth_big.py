from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from mpi_data.synth import write_big_fho_main
from tests.synth.test_synth_annotations import ACTION, BOX, FRAME, INTERVAL  # the real schema's keys

TOP = {"version", "date", "description", "metadata", "videos"}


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
         "no_critical" if a["critical_frames"] is None else
         "no_contact" if "contact_frame" not in a["critical_frames"] else
         "contact_null" if a["critical_frames"]["contact_frame"] is None else "full")
        for a in actions
    )
    assert kinds["rejected"] and kinds["no_frames"] and kinds["no_contact"] and kinds["no_critical"]
    assert kinds["full"] > 500 and kinds["contact_null"] > 500
    boxes = [b for a in actions for f in a["frames"] or () for b in f["boxes"]]
    assert any(b["structured_noun"] is None and b["_structured_noun"] for b in boxes)
    assert any(b["instance_number"] is None for b in boxes)
    assert any(isinstance(b["bbox"]["x"], int) for b in boxes) and any(isinstance(b["bbox"]["y"], float) for b in boxes)
    assert any(f["_pre_boxes"] for a in actions for f in a["frames"] or ())
    assert any(a["structured_verb"] is None and not a["is_rejected"] for a in actions)
    assert all(a["freeform_verb"] is None for a in actions)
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
