"""Hand-built Ego4D FHO rows in the real schema, for tests of single edge cases."""

from __future__ import annotations

import copy
import json
from pathlib import Path

W, H, FPS = 640, 480, 30.0
OFFSET = 300  # clip_parent_start_frame


def box(object_type="object_of_change", x=100.0, y=120.0, w=80.0, h=60.0, noun="lid_(cap,_cover,_lid)", inst=1):
    return {
        "object_type": object_type,
        "structured_noun": None if object_type.endswith("hand") else noun,
        "freeform_noun": None if object_type.endswith("hand") else noun.split("_(")[0],
        "instance_number": inst,
        "unsure_noun": False,
        "_structured_noun": None,
        "_freeform_noun": None,
        "bbox": {"x": x, "y": y, "width": w, "height": h},
    }


def frame(frame_type, clip_frame, boxes=None, offset=OFFSET):
    return {
        "frame_number": clip_frame + offset,
        "clip_frame_number": clip_frame,
        "frame_type": frame_type,
        "boxes": [box()] if boxes is None else boxes,
        "_pre_boxes": [],
        "_post_boxes": [],
    }


def action(uid="a1", pre=100, pnr=120, post=140, narration="#C C opens a paper bag", **over):
    types = {"pre_45": pre - 45, "pre_30": pre - 30, "pre_15": pre - 15, "pre_frame": pre,
             "contact_frame": pnr - 5, "pnr_frame": pnr, "post_frame": post}
    frames = [frame(t, f, boxes=[] if t.startswith("pre_") and t != "pre_frame" else None) for t, f in types.items()]
    a = {
        "warnings": [],
        "uid": uid,
        "start_sec": (pre - 60 + OFFSET) / FPS,
        "end_sec": (post + 60 + OFFSET) / FPS,
        "start_frame": pre - 60 + OFFSET,
        "end_frame": post + 60 + OFFSET,
        "is_valid_action": True,
        "is_partial": False,
        "clip_start_sec": (pre - 60) / FPS,
        "clip_end_sec": (post + 60) / FPS,
        "clip_start_frame": pre - 60,
        "clip_end_frame": post + 60,
        "narration_timestamp_sec": (pnr + OFFSET) / FPS,
        "clip_narration_timestamp_sec": pnr / FPS,
        "narration_text": narration,
        "narration_annotation_uid": f"n-{uid}",
        "structured_verb": "open_(open,_unbolt,_unbutton,_uncap,_unfold,_unlock,_unroll,_unscrew,_unwrap,_unzip)",
        "freeform_verb": "open",
        "state_transition": "closed to open",
        "critical_frames": {t: f + OFFSET for t, f in types.items()},
        "clip_critical_frames": dict(types),
        "frames": frames,
        "is_rejected": False,
        "is_invalid_annotation": False,
        "reject_reason": None,
        "stage": "post_period",
    }
    a.update(over)
    return a


def interval(actions, clip_uid="clip-1", start=OFFSET, end=OFFSET + 9000, redacted=False):
    return {
        "clip_id": "17", "clip_uid": clip_uid, "start_sec": 0.0, "end_sec": (end - start) / FPS,
        "start_frame": 0, "end_frame": end - start,
        "clip_parent_start_sec": start / FPS, "clip_parent_end_sec": end / FPS,
        "clip_parent_start_frame": start, "clip_parent_end_frame": end,
        "redacted": redacted, "narrated_actions": actions,
    }


def video(intervals, video_uid="video-1", num_frames=20000):
    return {
        "video_uid": video_uid,
        "video_metadata": {"video_start_pts": 0, "video_base_numerator": 1, "video_base_denominator": 30000,
                           "duration_sec": num_frames / FPS, "num_frames": num_frames, "fps": FPS,
                           "width": W, "height": H, "rotation": 0},
        "annotated_intervals": intervals,
    }


def v2_file(videos):
    return {"version": "2.1", "date": "2022-11-29", "description": "FHO main", "metadata": {}, "videos": videos}


def v1_frame(clip_frame, boxes=None, offset=OFFSET):
    bb = [box()] if boxes is None else boxes
    return {"frame_number": clip_frame + offset, "clip_frame_number": clip_frame, "width": W, "height": H,
            "bbox": [{k: b[k] for k in ("object_type", "structured_noun", "instance_number", "bbox")} for b in bb]}


def v1_clip(clip_uid="clip-1", pre=100, pnr=120, post=140, video_uid="video-1", **over):
    c = {"video_uid": video_uid, "clip_id": 17, "clip_uid": clip_uid,
         "clip_parent_start_sec": OFFSET / FPS, "clip_parent_end_sec": (OFFSET + 9000) / FPS,
         "clip_parent_start_frame": OFFSET, "clip_parent_end_frame": OFFSET + 9000,
         "pre_frame": v1_frame(pre), "pnr_frame": v1_frame(pnr), "post_frame": v1_frame(post)}
    c.update(over)
    return c


def v1_file(clips, split="train"):
    return {"version": "1.0", "date": "2022-02-01", "description": "SCOD", "split": split, "clips": clips}


def write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def clone(obj):
    return copy.deepcopy(obj)
