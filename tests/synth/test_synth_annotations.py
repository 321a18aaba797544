from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from mpi_data.records import RejectReason
from mpi_data.synth import SynthConfig, generate
from mpi_data.synth.barcode import BAND_BOTTOM
from mpi_data.synth.pixels import pixel_span

V2 = "v2/annotations/fho_main.json"
V1 = ("v1/annotations/fho_scod_train.json", "v1/annotations/fho_scod_val.json")

TOP = {"version", "date", "description", "metadata", "videos"}
VIDEO = {"video_uid", "video_metadata", "annotated_intervals"}
VIDEO_META = {"video_start_pts", "video_base_numerator", "video_base_denominator", "duration_sec", "num_frames", "fps",
              "width", "height", "rotation"}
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
BBOX = {"x", "y", "width", "height"}
FRAME_TYPES = {"pre_45", "pre_30", "pre_15", "pre_frame", "contact_frame", "pnr_frame", "post_frame"}
V1_TOP = {"version", "date", "description", "split", "clips"}
V1_CLIP = {"video_uid", "clip_id", "clip_uid", "clip_parent_start_sec", "clip_parent_end_sec",
           "clip_parent_start_frame", "clip_parent_end_frame", "pre_frame", "pnr_frame", "post_frame"}
V1_FRAME = {"frame_number", "clip_frame_number", "width", "height", "bbox"}
V1_BOX = {"object_type", "structured_noun", "instance_number", "bbox"}

V2_CASES = {
    "plain": "accepted", "plain_fractional": "accepted", "duplicate_original": "accepted",
    "duplicate_copy": "duplicate_uid", "rejected": "rejected", "invalid_annotation": "invalid_annotation",
    "not_valid_action": "invalid_annotation", "no_frames": "no_frames", "missing_keyframe": "missing_keyframe",
    "empty_boxes": "accepted", "no_target_box": "no_target_box", "degenerate_zero_width": "degenerate_box",
    "degenerate_outside_frame": "degenerate_box", "clamped_hand": "accepted", "zero_area_box_dropped": "accepted",
    "multi_instance": "accepted", "same_uid_different_action": "accepted", "redacted_interval": "redacted_interval",
    "narration_other_person": "accepted", "narration_unsure": "accepted", "narration_whitespace": "accepted",
    "past_video_end": "frame_out_of_range", "inconsistent_frame_numbers": "inconsistent_frame_numbers",
    "offset_warning": "accepted", "short_interval": "accepted", "contact_missing": "accepted",
    "target_mostly_outside_crop": "accepted",
}


def _actions(doc: dict[str, Any]) -> list[tuple[dict[str, Any], dict[str, Any], dict[str, Any]]]:
    return [(v, iv, a) for v in doc["videos"] for iv in v["annotated_intervals"] for a in iv["narrated_actions"]]


def _by_case(synth: Any, rel: str = V2) -> dict[str, list[tuple[str, dict[str, Any]]]]:
    rows = synth.truth["annotation_files"][rel]
    out: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for r in rows["accepted"]:
        out.setdefault(r["case"], []).append(("accepted", r))
    for r in rows["rejected"]:
        out.setdefault(r["case"], []).append((r["reason"], r))
    return out


def _at(doc: dict[str, Any], json_path: str) -> Any:
    node: Any = doc
    for part in json_path.split("."):
        name, _, idx = part.partition("[")
        node = node[name][int(idx[:-1])]
    return node


def test_deterministic(synth: Any, tmp_path: Path) -> None:
    kwargs = dict(synth.cfg.model_dump())
    kwargs.update(root=tmp_path / "again", videos=False)
    truth = generate(SynthConfig(**kwargs))
    again = tmp_path / "again"
    for rel in (V2, *V1, "ego4d.json"):
        assert (again / rel).read_bytes() == (synth.root / rel).read_bytes(), rel
    t1, t2 = json.loads(truth.read_text()), dict(synth.truth)
    assert t1.pop("config")["root"] != t2.pop("config")["root"]
    assert t1 == t2
    # and byte-identical for the same config
    first = truth.read_bytes()
    assert generate(SynthConfig(**kwargs)).read_bytes() == first
    assert truth.read_bytes().decode().startswith('{\n "annotation_files"')  # sorted keys, indent 1


def test_v2_schema(synth: Any) -> None:
    doc = synth.load(V2)
    assert set(doc) == TOP
    for v in doc["videos"]:
        assert set(v) == VIDEO and set(v["video_metadata"]) == VIDEO_META
        assert v["video_metadata"]["num_frames"] == int(synth.cfg.video_seconds * synth.cfg.fps)
        for iv in v["annotated_intervals"]:
            assert set(iv) == INTERVAL
            assert isinstance(iv["clip_id"], str)
            if iv["redacted"]:
                assert iv["narrated_actions"] == []
    for _, iv, a in _actions(doc):
        assert set(a) == ACTION
        for key in ("critical_frames", "clip_critical_frames"):
            if a[key] is not None:
                assert set(a[key]) <= FRAME_TYPES and {"pre_frame", "pnr_frame", "post_frame"} <= set(a[key])
        for f in a["frames"] or ():
            assert set(f) == FRAME and f["frame_type"] in FRAME_TYPES
            for b in f["boxes"]:
                assert set(b) == BOX and set(b["bbox"]) == BBOX
                if b["object_type"].endswith("hand"):
                    assert b["structured_noun"] is None and b["freeform_noun"] is None
                else:
                    assert b["_structured_noun"].count("_(") == 1
                    assert b["structured_noun"] in (None, b["_structured_noun"])
                    assert b["structured_noun"] or b["freeform_noun"], "an object keeps a readable noun"
                for side in f["_pre_boxes"] + f["_post_boxes"]:
                    assert set(side) == BOX and set(side["bbox"]) == BBOX
        if a["structured_verb"] is not None:
            assert a["structured_verb"].endswith(")") and "_(" in a["structured_verb"]
        assert len(a["uid"]) == 36 and a["uid"].count("-") == 4


def test_v1_and_metadata_schema(synth: Any) -> None:
    v2_clips = {iv["clip_uid"] for v in synth.load(V2)["videos"] for iv in v["annotated_intervals"]}
    for rel, split in zip(V1, ("train", "val"), strict=True):
        doc = synth.load(rel)
        assert set(doc) == V1_TOP and doc["split"] == split
        for c in doc["clips"]:
            assert set(c) == V1_CLIP
            assert c["clip_uid"] in v2_clips
            for key in ("pre_frame", "pnr_frame", "post_frame"):
                if c[key] is not None:
                    assert set(c[key]) == V1_FRAME
                    for b in c[key]["bbox"]:
                        assert set(b) == V1_BOX and set(b["bbox"]) == BBOX
    meta = synth.load("ego4d.json")
    assert {v["video_uid"] for v in meta["videos"]} == {v["video_uid"] for v in synth.truth["videos"]}
    for v in meta["videos"]:
        assert {"fps", "width", "height", "num_frames", "duration_sec"} <= set(v["video_metadata"])
    truth_clips = {c["clip_uid"]: c for v in synth.truth["videos"] for c in v["clips"]}
    for c in meta["clips"]:
        t = truth_clips[c["clip_uid"]]
        assert (c["video_start_frame"], c["video_end_frame"]) == (t["start_frame"], t["end_frame"])
        assert c["video_start_frame"] > 0


def test_every_edge_case_present(synth: Any) -> None:
    by_case = _by_case(synth)
    for case, outcome in V2_CASES.items():
        assert case in by_case, case
        assert {o for o, _ in by_case[case]} == {outcome}, case
    doc = synth.load(V2)
    one = {case: _at(doc, rows[0][1]["json_path"]) for case, rows in by_case.items()}
    assert one["rejected"]["is_rejected"] and one["rejected"]["reject_reason"]
    rej = one["rejected"]
    assert rej["frames"] is None and rej["critical_frames"] is None and rej["clip_critical_frames"] is None
    assert one["invalid_annotation"]["is_invalid_annotation"]
    assert not one["not_valid_action"]["is_valid_action"]
    assert one["no_frames"]["frames"] is None and one["no_frames"]["critical_frames"]
    assert one["no_frames"]["stage"] == "critical_frame"
    assert "post_frame" not in {f["frame_type"] for f in one["missing_keyframe"]["frames"]}
    assert "post_frame" in one["missing_keyframe"]["critical_frames"]
    empty = {f["frame_type"]: f["boxes"] for f in one["empty_boxes"]["frames"]}
    assert empty["pre_45"] == [] and empty["pre_frame"] == [] and empty["pnr_frame"]
    pnr = next(f for f in one["no_target_box"]["frames"] if f["frame_type"] == "pnr_frame")
    assert pnr["boxes"] and all(b["object_type"].endswith("hand") for b in pnr["boxes"])
    post = next(f for f in one["degenerate_zero_width"]["frames"] if f["frame_type"] == "post_frame")
    assert [b["bbox"]["width"] for b in post["boxes"] if b["object_type"] == "object_of_change"] == [0.0]
    post = next(f for f in one["degenerate_outside_frame"]["frames"] if f["frame_type"] == "post_frame")
    ooc = [b["bbox"] for b in post["boxes"] if b["object_type"] == "object_of_change"]
    assert len(ooc) == 1 and ooc[0]["x"] >= synth.cfg.width
    clamped = [b["bbox"] for f in one["clamped_hand"]["frames"] for b in f["boxes"]
               if b["object_type"].endswith("hand")]
    assert any(b["x"] < 0 for b in clamped)
    assert any(b["x"] + b["width"] > synth.cfg.width for b in clamped)
    multi = Counter((b["object_type"], b["instance_number"]) for b in one["multi_instance"]["frames"][3]["boxes"])
    assert multi[("object_of_change", 1)] == multi[("object_of_change", 2)] == multi[("tool", 2)] == 1
    # exact duplicate right after its original; same uid with other frames later
    orig_path = by_case["duplicate_original"][0][1]["json_path"]
    copy_path = by_case["duplicate_copy"][0][1]["json_path"]
    assert _at(doc, orig_path) == _at(doc, copy_path)
    assert int(copy_path.rsplit("[", 1)[1][:-1]) == int(orig_path.rsplit("[", 1)[1][:-1]) + 1
    same = by_case["same_uid_different_action"][0][1]
    assert same["duplicate_uid_of_different_action"]
    assert same["action_uid"] == by_case["plain_fractional"][0][1]["action_uid"]
    assert _at(doc, same["json_path"])["frames"] != _at(doc, by_case["plain_fractional"][0][1]["json_path"])["frames"]
    # narration text edge cases
    narrations = {a["narration_text"] for _, _, a in _actions(doc)}
    assert any(n.startswith("#O ") for n in narrations)
    assert any("#unsure" in n for n in narrations)
    assert any("  " in n and n.endswith(". ") or n.endswith(".  ") for n in narrations)
    # frames past the end of the video
    n_frames = synth.truth["videos"][0]["num_frames"]
    assert max(one["past_video_end"]["critical_frames"].values()) >= n_frames
    # one frame's clip offset differs by >= 2
    offs = {f["frame_number"] - f["clip_frame_number"] for f in one["inconsistent_frame_numbers"]["frames"]}
    assert len(offs) == 2 and max(offs) - min(offs) >= 2
    # the offset-warning interval's clip_parent_start_frame is 1 off its actions' offset
    iv = _at(doc, by_case["offset_warning"][0][1]["json_path"].rsplit(".", 1)[0])
    offs = {f["frame_number"] - f["clip_frame_number"] for a in iv["narrated_actions"] for f in a["frames"]}
    assert len(offs) == 1 and abs(offs.pop() - iv["clip_parent_start_frame"]) == 1
    assert all(r["offset_warning"] for _, r in by_case["offset_warning"])
    iv = _at(doc, by_case["short_interval"][0][1]["json_path"].rsplit(".", 1)[0])
    assert iv["end_frame"] - iv["start_frame"] < 240
    assert "contact_frame" not in one["contact_missing"]["critical_frames"]
    crop = by_case["target_mostly_outside_crop"][0][1]
    assert all(
        b["visible_center_crop"] < 0.5 for f in crop["frames"].values() for b in f["boxes"]
        if b["object_type"] == "object_of_change"
    )


def test_v1_edge_cases(synth: Any) -> None:
    train = _by_case(synth, V1[0])
    val = _by_case(synth, V1[1])
    assert {o for o, _ in train["good"]} == {"accepted"} and len(train["good"]) >= 2 and len(val["good"]) >= 2
    for case, reason in [("missing_keyframe", "missing_keyframe"), ("no_target_box", "no_target_box"),
                         ("degenerate_box", "degenerate_box"), ("duplicate_copy", "duplicate_uid"),
                         ("frame_out_of_range", "frame_out_of_range")]:
        assert [o for o, _ in train[case]] == [reason], case
    doc = synth.load(V1[0])
    clips = doc["clips"]
    for i, c in enumerate(clips):
        uid = f"{c['clip_uid']}@{c['pnr_frame']['clip_frame_number']}"
        rows = [r for _, r in sum(train.values(), []) if r["json_path"] == f"clips[{i}]"]
        assert rows[0]["action_uid"] == uid
    dup = train["duplicate_copy"][0][1]["json_path"]
    i = int(dup[6:-1])
    assert clips[i] == clips[i - 1]
    assert _at(doc, train["missing_keyframe"][0][1]["json_path"])["post_frame"] is None
    for _, r in train["good"]:
        assert r["caption"] is None and r["narration"] is None


def test_reject_reasons_are_record_codes(synth: Any) -> None:
    codes = {r.value for r in RejectReason}
    for rows in synth.truth["annotation_files"].values():
        assert rows["rejected"] and {r["reason"] for r in rows["rejected"]} <= codes


def test_truth_matches_annotations(synth: Any) -> None:
    cfg = synth.cfg
    doc = synth.load(V2)
    rows = synth.truth["annotation_files"][V2]
    n_items = len(_actions(doc)) + sum(iv["redacted"] for v in doc["videos"] for iv in v["annotated_intervals"])
    assert len(rows["accepted"]) + len(rows["rejected"]) == n_items
    assert len(rows["accepted"]) > len(rows["rejected"])
    slots = {"init": "pre_frame", "trans": "pnr_frame", "final": "post_frame"}
    clip_start = {c["clip_uid"]: c["start_frame"] for v in synth.truth["videos"] for c in v["clips"]}
    band = BAND_BOTTOM * cfg.height
    for r in rows["accepted"]:
        a = _at(doc, r["json_path"])
        assert a["uid"] == r["action_uid"]
        assert r["narration"] == a["narration_text"]
        frames = {f["frame_type"]: f for f in a["frames"]}
        for slot, ft in slots.items():
            t, f = r["frames"][slot], frames[ft]
            assert (t["video_frame"], t["clip_frame"]) == (f["frame_number"], f["clip_frame_number"])
            assert t["video_frame"] - t["clip_frame"] == clip_start[r["clip_uid"]]
            assert len(t["boxes"]) <= len(f["boxes"])
            for b in t["boxes"]:
                assert 0 <= b["x0"] < b["x1"] <= cfg.width and band < b["y0"] < b["y1"] <= cfg.height
                assert 0.0 <= b["visible_center_crop"] <= 1.0
    captions = {r["narration"]: r["caption"] for r in rows["accepted"]}
    assert captions["#O man X hands the cup to C"] == "man X hands the cup to C"
    assert captions["#C C picks up #unsure from the table"] == "picks up something from the table"
    assert captions["#C C opens  the  fridge door.  "] == "opens the fridge door"
    by_case = _by_case(synth)
    dropped = by_case["zero_area_box_dropped"][0][1]
    a = _at(doc, dropped["json_path"])
    n_annotated = sum(len(f["boxes"]) for f in a["frames"] if f["frame_type"] in ("pnr_frame", "post_frame"))
    assert sum(len(dropped["frames"][s]["boxes"]) for s in ("trans", "final")) == n_annotated - 2
    clamped = by_case["clamped_hand"][0][1]
    assert any(b["x0"] == 0.0 for f in clamped["frames"].values() for b in f["boxes"])
    assert any(b["x1"] == cfg.width for f in clamped["frames"].values() for b in f["boxes"])
    assert any(b["y1"] == cfg.height for f in clamped["frames"].values() for b in f["boxes"])
    fractional = [b for r in rows["accepted"] for f in r["frames"].values() for b in f["boxes"] if b["x0"] % 1]
    integral = [b for r in rows["accepted"] for f in r["frames"].values() for b in f["boxes"] if not b["x0"] % 1]
    assert 0 < len(fractional) < len(integral)


def test_layout_rules(synth: Any) -> None:
    """Frames, boxes and colours follow the rules the pixel checks rely on."""
    cfg = synth.cfg
    doc = synth.load(V2)
    band = int(round(BAND_BOTTOM * cfg.height))
    seen_frames: dict[tuple[str, int], str] = {}
    uid_frames: set[tuple[str, str]] = set()
    for v, _, a in _actions(doc):
        # the planned frames: critical_frames where written (a null contact_frame left out), else the frames list
        cf = a["critical_frames"] or {f["frame_type"]: f["frame_number"] for f in a["frames"] or ()}
        cf = {k: f for k, f in cf.items() if f is not None}
        if not cf:
            continue
        key = json.dumps([a["uid"], cf], sort_keys=True)
        if (v["video_uid"], key) in uid_frames:
            continue  # the exact duplicate shares its original's frames
        uid_frames.add((v["video_uid"], key))
        assert 10 <= cf["pnr_frame"] - cf["pre_frame"] <= 40
        assert 10 <= cf["post_frame"] - cf["pnr_frame"] <= 40
        assert cf["pre_frame"] - cf["pre_45"] == 45 and cf["pre_frame"] - cf["pre_15"] == 15
        assert max(cf.values()) - min(cf.values()) < cfg.gop
        for f in cf.values():
            assert (v["video_uid"], f) not in seen_frames, "two actions share a frame"
            seen_frames[(v["video_uid"], f)] = a["uid"]
        for f in a["frames"] or ():
            rects = []
            for b in f["boxes"]:
                bb = b["bbox"]
                x0, x1 = pixel_span(bb["x"], bb["width"], cfg.width)
                y0, y1 = pixel_span(bb["y"], bb["height"], cfg.height)
                if x1 > x0 and y1 > y0:
                    assert y0 >= band, "box over the barcode band"
                    rects.append((x0, y0, x1, y1))
            for i, p in enumerate(rects):
                for q in rects[i + 1 :]:
                    assert p[2] <= q[0] or q[2] <= p[0] or p[3] <= q[1] or q[3] <= p[1], "boxes overlap"
    # colours: unique per (action, object type, instance); at least 40 apart within one frame
    colours: dict[tuple[int, ...], tuple[str, str, int]] = {}
    for r in synth.truth["annotation_files"][V2]["accepted"]:
        frame_colours = []
        for f in r["frames"].values():
            for b in f["boxes"]:
                key = (r["json_path"], b["object_type"], b["instance_number"])
                c = tuple(b["color"])
                assert colours.setdefault(c, key) == key, "colour reused"
                assert max(c) - min(c) >= 100, "colour not saturated"
                frame_colours.append(c)
            cs = sorted({tuple(b["color"]) for b in f["boxes"]})
            for i, p in enumerate(cs):
                for q in cs[i + 1 :]:
                    assert max(abs(x - y) for x, y in zip(p, q, strict=True)) >= 40


def test_objects_move_between_keyframes(synth: Any) -> None:
    moved = 0
    rows = synth.truth["annotation_files"][V2]["accepted"]
    for r in rows:
        pos = {}
        for slot, f in r["frames"].items():
            for b in f["boxes"]:
                pos.setdefault((b["object_type"], b["instance_number"]), {})[slot] = (b["x0"], b["y0"])
        ooc = pos.get(("object_of_change", 1)) or pos.get(("object_of_change", None), {})  # null: written so
        if len(ooc) >= 2:
            assert len(set(ooc.values())) == len(ooc), r["case"]
            moved += 1
    assert moved == len(rows)


def test_v2_rows_have_the_real_shapes(synth: Any) -> None:
    """Keys present with null, the underscore keys and mixed int/float boxes, at about the rates of real rows."""
    doc = synth.load(V2)
    acts = [a for _, _, a in _actions(doc)]
    assert all((a["critical_frames"] is None) == (a["clip_critical_frames"] is None) for a in acts)
    assert any(a["critical_frames"] is None and a["frames"] for a in acts), "null beside frames, not only on rejects"
    crit = [a for a in acts if a["critical_frames"] is not None and "contact_frame" in a["critical_frames"]]
    contact_null = [a for a in crit if a["critical_frames"]["contact_frame"] is None]
    assert 0.3 < len(contact_null) / len(crit) < 0.7
    assert all(a["clip_critical_frames"]["contact_frame"] is None for a in contact_null)
    assert all(a["freeform_verb"] is None for a in acts)
    no_verb = [a for a in acts if a["structured_verb"] is None]
    assert all(a["state_transition"] is None for a in no_verb)
    assert {a["uid"] for a in acts if a["is_rejected"]} < {a["uid"] for a in no_verb}
    assert all((a["reject_reason"] is None) != a["is_rejected"] for a in acts)
    frames = [f for a in acts for f in a["frames"] or ()]
    boxes = [b for f in frames for b in f["boxes"]]
    objects = [b for b in boxes if not b["object_type"].endswith("hand")]
    assert 0.3 < sum(b["structured_noun"] is None for b in boxes) / len(boxes) < 0.7
    assert 0.5 < sum(b["freeform_noun"] is None for b in boxes) / len(boxes)
    assert any(b["structured_noun"] is None for b in objects)
    assert 0 < sum(b["instance_number"] is None for b in boxes) / len(boxes) < 0.1
    values = [v for b in boxes for v in b["bbox"].values()]
    assert any(type(v) is int for v in values) and any(type(v) is float and v.is_integer() for v in values)
    assert any(type(v) is float and not v.is_integer() for v in values)
    assert 0.1 < sum(bool(f["_pre_boxes"]) for f in frames) / len(frames) < 0.5
    assert any(f["_post_boxes"] for f in frames)
    assert {v["video_metadata"]["rotation"] for v in doc["videos"]} == {0, None}
