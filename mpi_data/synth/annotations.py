"""JSON documents of a synthetic root: v2 fho_main.json, v1 fho_scod_*.json, ego4d.json and the truth file."""

from __future__ import annotations

import hashlib
import uuid
from typing import Any

from mpi_data.synth.config import SynthConfig
from mpi_data.synth.plan import (
    ACCEPTED,
    KEYFRAMES,
    ActionPlan,
    BoxPlan,
    ClipPlan,
    IntervalPlan,
    Plan,
    V1EntryPlan,
    VideoPlan,
)

DATE = "2023-01-30"
V2_FILE = "v2/annotations/fho_main.json"
V1_FILES = {"train": "v1/annotations/fho_scod_train.json", "val": "v1/annotations/fho_scod_val.json"}
TRUTH_FILE = "synth_truth.json"


def video_file(uid: str) -> str:
    return f"v2/full_scale/{uid}.mp4"


def clip_file(uid: str) -> str:
    return f"v2/clips/{uid}.mp4"


def _num(v: float) -> float:
    return float(v)


def box_json(b: BoxPlan) -> dict[str, Any]:
    return {
        "object_type": b.object_type,
        "structured_noun": b.noun,
        "freeform_noun": b.freeform,
        "instance_number": b.instance,
        "unsure_noun": b.unsure,
        "_structured_noun": b.noun,
        "_freeform_noun": b.freeform,
        "bbox": {"x": _num(b.x), "y": _num(b.y), "width": _num(b.w), "height": _num(b.h)},
    }


def video_metadata(cfg: SynthConfig) -> dict[str, Any]:
    return {
        "video_start_pts": 0,
        "video_base_numerator": 1,
        "video_base_denominator": cfg.fps,
        "duration_sec": cfg.num_frames / cfg.fps,
        "num_frames": cfg.num_frames,
        "fps": float(cfg.fps),
        "width": cfg.width,
        "height": cfg.height,
        "rotation": 0,
    }


def action_json(cfg: SynthConfig, clip: ClipPlan, a: ActionPlan) -> dict[str, Any]:
    fps = cfg.fps
    s, e = a.window
    off = clip.start
    n = a.narration
    frames = None
    if a.frames is not None:
        frames = [
            {
                "frame_number": f.frame_number,
                "clip_frame_number": f.clip_frame_number,
                "frame_type": f.frame_type,
                "boxes": [box_json(b) for b in f.boxes],
                "_pre_boxes": [],
                "_post_boxes": [],
            }
            for f in a.frames
        ]
    return {
        "warnings": list(a.warnings),
        "uid": a.uid,
        "start_sec": s / fps,
        "end_sec": e / fps,
        "start_frame": s,
        "end_frame": e,
        "is_valid_action": a.is_valid_action,
        "is_partial": False,
        "clip_start_sec": (s - off) / fps,
        "clip_end_sec": (e - off) / fps,
        "clip_start_frame": s - off,
        "clip_end_frame": e - off,
        "narration_timestamp_sec": a.narration_frame / fps,
        "clip_narration_timestamp_sec": (a.narration_frame - off) / fps,
        "narration_text": n.text,
        "narration_annotation_uid": _derived_uuid(a.uid, "narration", a.narration_frame),
        "structured_verb": n.verb,
        "freeform_verb": n.freeform_verb,
        "state_transition": f"{n.freeform_noun}: before {n.freeform_verb} -> after {n.freeform_verb}",
        "critical_frames": dict(a.critical) if a.critical is not None else None,
        "clip_critical_frames": dict(a.clip_critical) if a.clip_critical is not None else None,
        "frames": frames,
        "is_rejected": a.is_rejected,
        "is_invalid_annotation": a.is_invalid_annotation,
        "reject_reason": a.reject_reason,
        "stage": a.stage,
    }


def _derived_uuid(uid: str, *parts: object) -> str:
    digest = hashlib.sha256(("/".join([uid, *map(str, parts)])).encode()).digest()
    return str(uuid.UUID(bytes=digest[:16], version=4))


def interval_json(cfg: SynthConfig, clip: ClipPlan, iv: IntervalPlan) -> dict[str, Any]:
    fps = cfg.fps
    return {
        "clip_id": clip.clip_id,
        "clip_uid": clip.uid,
        "start_sec": iv.start_frame / fps,
        "end_sec": iv.end_frame / fps,
        "start_frame": iv.start_frame,
        "end_frame": iv.end_frame,
        "clip_parent_start_sec": iv.clip_parent_start_sec,
        "clip_parent_end_sec": clip.end / fps,
        "clip_parent_start_frame": iv.clip_parent_start_frame,
        "clip_parent_end_frame": clip.end,
        "redacted": iv.redacted,
        "narrated_actions": [action_json(cfg, clip, a) for a in iv.actions],
    }


def fho_main(cfg: SynthConfig, plan: Plan) -> dict[str, Any]:
    return {
        "version": "2",
        "date": DATE,
        "description": "Synthetic Ego4D FHO main annotations (mpi_data.synth)",
        "metadata": {"seed": cfg.seed, "generator": "mpi_data.synth", "num_videos": cfg.num_videos},
        "videos": [
            {
                "video_uid": v.uid,
                "video_metadata": video_metadata(cfg),
                "annotated_intervals": [interval_json(cfg, c, iv) for c in v.clips for iv in c.intervals],
            }
            for v in plan.videos
        ],
    }


def _v1_frame(cfg: SynthConfig, f: Any) -> dict[str, Any] | None:
    if f is None:
        return None
    return {
        "frame_number": f.frame_number,
        "clip_frame_number": f.clip_frame_number,
        "width": cfg.width,
        "height": cfg.height,
        "bbox": [
            {
                "object_type": b.object_type,
                "structured_noun": b.noun,
                "instance_number": b.instance,
                "bbox": {"x": _num(b.x), "y": _num(b.y), "width": _num(b.w), "height": _num(b.h)},
            }
            for b in f.boxes
        ],
    }


def fho_scod(cfg: SynthConfig, plan: Plan, split: str) -> dict[str, Any]:
    fps = cfg.fps
    clips = []
    for e in plan.v1[split]:
        c = e.clip
        clips.append(
            {
                "video_uid": e.video.uid,
                "clip_id": c.clip_id,
                "clip_uid": c.uid,
                "clip_parent_start_sec": c.start / fps,
                "clip_parent_end_sec": c.end / fps,
                "clip_parent_start_frame": c.start,
                "clip_parent_end_frame": c.end,
                "pre_frame": _v1_frame(cfg, e.frames["pre_frame"]),
                "pnr_frame": _v1_frame(cfg, e.frames["pnr_frame"]),
                "post_frame": _v1_frame(cfg, e.frames["post_frame"]),
            }
        )
    return {
        "version": "1",
        "date": DATE,
        "description": f"Synthetic Ego4D FHO state change object detection, {split} (mpi_data.synth)",
        "split": split,
        "clips": clips,
    }


def ego4d_json(cfg: SynthConfig, plan: Plan) -> dict[str, Any]:
    fps = cfg.fps
    videos = []
    clips = []
    for v in plan.videos:
        meta = video_metadata(cfg)
        meta.update(
            {
                "video_codec": "h264",
                "display_resolution_width": cfg.width,
                "display_resolution_height": cfg.height,
                "video_duration_sec": cfg.num_frames / fps,
            }
        )
        videos.append({"video_uid": v.uid, "duration_sec": cfg.num_frames / fps, "video_metadata": meta})
        for c in v.clips:
            clips.append(
                {
                    "clip_uid": c.uid,
                    "clip_id": c.clip_id,
                    "video_uid": v.uid,
                    "video_start_sec": c.start / fps,
                    "video_end_sec": c.end / fps,
                    "video_start_frame": c.start,
                    "video_end_frame": c.end,
                    "start_frame": c.start,
                    "end_frame": c.end,
                    "clip_metadata": {"fps": float(fps), "num_frames": c.end - c.start, "width": cfg.width,
                                      "height": cfg.height},
                }
            )
    return {
        "version": "v2",
        "date": DATE,
        "description": "Synthetic Ego4D metadata (mpi_data.synth); clip frame ranges are [start, end)",
        "videos": videos,
        "clips": clips,
    }


# ---- truth ----------------------------------------------------------------------------------------------------
def _truth_boxes(cfg: SynthConfig, boxes: list[BoxPlan]) -> list[dict[str, Any]]:
    W, H = cfg.width, cfg.height
    sx0, sx1 = cfg.square_x0, cfg.square_x0 + H
    out = []
    for b in boxes:
        x0, y0, x1, y1 = b.clamped(W, H)
        area = (x1 - x0) * (y1 - y0)
        if not (x1 > x0 and y1 > y0):
            continue
        vis_w = max(0.0, min(x1, sx1) - max(x0, sx0))
        out.append(
            {
                "object_type": b.object_type,
                "instance_number": b.instance,
                "noun": b.noun,
                "x0": x0,
                "y0": y0,
                "x1": x1,
                "y1": y1,
                "color": list(b.color),
                "visible_center_crop": round(vis_w * (y1 - y0) / area, 6),
            }
        )
    return out


def _truth_frames(cfg: SynthConfig, get: Any) -> dict[str, Any]:
    out = {}
    for slot, ft in KEYFRAMES.items():
        f = get(ft)
        out[slot] = {"video_frame": f.frame_number, "clip_frame": f.clip_frame_number,
                     "boxes": _truth_boxes(cfg, f.boxes)}
    return out


def _v2_truth(cfg: SynthConfig, plan: Plan) -> dict[str, Any]:
    accepted, rejected = [], []
    for v, c, iv in plan.intervals():
        if iv.redacted:
            rejected.append({"action_uid": None, "video_uid": v.uid, "clip_uid": c.uid, "reason": "redacted_interval",
                             "case": "redacted_interval", "json_path": iv.json_path})
        for a in iv.actions:
            if a.expected != ACCEPTED:
                rejected.append({"action_uid": a.uid, "video_uid": v.uid, "clip_uid": c.uid, "reason": a.expected,
                                 "case": a.case, "json_path": a.json_path})
                continue
            n = a.narration
            accepted.append(
                {
                    "action_uid": a.uid,
                    "video_uid": v.uid,
                    "clip_uid": c.uid,
                    "clip_offset": c.start,
                    "offset_warning": a.offset_warning,
                    "duplicate_uid_of_different_action": a.duplicate_uid_of_different_action,
                    "narration": n.text,
                    "caption": n.caption,
                    "verb": n.verb,
                    "noun": n.noun,
                    "case": a.case,
                    "json_path": a.json_path,
                    "frames": _truth_frames(cfg, a.frame),
                }
            )
    return {"accepted": accepted, "rejected": rejected}


def _v1_truth(cfg: SynthConfig, entries: list[V1EntryPlan]) -> dict[str, Any]:
    accepted, rejected = [], []
    for e in entries:
        pnr = e.frames["pnr_frame"]
        if e.expected != ACCEPTED or pnr is None:
            rejected.append({"action_uid": e.uid, "video_uid": e.video.uid, "clip_uid": e.clip.uid,
                             "reason": e.expected, "case": e.case, "json_path": e.json_path})
            continue
        accepted.append(
            {
                "action_uid": e.uid,
                "video_uid": e.video.uid,
                "clip_uid": e.clip.uid,
                "clip_offset": e.clip.start,
                "offset_warning": False,
                "duplicate_uid_of_different_action": False,
                "narration": None,
                "caption": None,
                "verb": None,
                "noun": next((b.noun for b in pnr.boxes if b.object_type == "object_of_change"), None),
                "case": e.case,
                "json_path": e.json_path,
                "frames": _truth_frames(cfg, lambda ft, e=e: e.frames[ft]),
            }
        )
    return {"accepted": accepted, "rejected": rejected}


def truth_json(cfg: SynthConfig, plan: Plan) -> dict[str, Any]:
    files: dict[str, Any] = {V2_FILE: _v2_truth(cfg, plan)}
    for split, name in V1_FILES.items():
        files[name] = _v1_truth(cfg, plan.v1[split])
    return {
        "config": cfg.model_dump(mode="json"),
        "videos": [_video_truth(cfg, v) for v in plan.videos],
        "annotation_files": files,
    }


def _video_truth(cfg: SynthConfig, v: VideoPlan) -> dict[str, Any]:
    return {
        "video_uid": v.uid,
        "num_frames": v.num_frames,
        "width": cfg.width,
        "height": cfg.height,
        "fps": cfg.fps,
        "file": video_file(v.uid),
        "clips": [
            {"clip_uid": c.uid, "clip_id": c.clip_id, "start_frame": c.start, "end_frame": c.end,
             "file": clip_file(c.uid)}
            for c in v.clips
        ],
    }
