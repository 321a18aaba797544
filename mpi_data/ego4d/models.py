"""Pydantic models of the Ego4D FHO annotation rows the reader uses.

Strict on the fields we read (types, ranges; no silent "1" -> 1 coercion), tolerant of every other field: real files
carry many more keys (`_pre_boxes`, `warnings`, `stage`, ...) and new ones appear between releases.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _In(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True, frozen=True)


class BBox(_In):
    x: float
    y: float
    width: float
    height: float


class InBox(_In):
    object_type: str
    structured_noun: str | None = None
    freeform_noun: str | None = None
    instance_number: int | None = None
    bbox: BBox


class InFrame(_In):
    """One entry of a v2 action's `frames` list."""

    frame_number: int
    clip_frame_number: int
    frame_type: str
    boxes: list[InBox] | None = None


class NarratedAction(_In):
    """One `narrated_actions[]` row of v2 `fho_main.json`."""

    uid: str = Field(min_length=1)
    is_rejected: bool
    is_invalid_annotation: bool
    is_valid_action: bool = True
    reject_reason: str | None = None
    stage: str | None = None
    narration_text: str | None = None
    structured_verb: str | None = None
    freeform_verb: str | None = None
    critical_frames: dict[str, int] | None = None
    frames: list[InFrame] | None


class Interval(_In):
    """One `annotated_intervals[]` row, without its actions (those are validated one by one)."""

    clip_uid: str = Field(min_length=1)
    clip_id: str | int | None = None
    clip_parent_start_frame: int
    clip_parent_end_frame: int | None = None
    redacted: bool = False
    narrated_actions: list[object]


class VideoMetadata(_In):
    fps: float | None = Field(None, gt=0)
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    num_frames: int | None = Field(None, ge=0)


class Video(_In):
    """One `videos[]` row of v2 `fho_main.json`, without its intervals."""

    video_uid: str = Field(min_length=1)
    video_metadata: VideoMetadata | None = None
    annotated_intervals: list[object]


class V1Frame(_In):
    """`pre_frame` / `pnr_frame` / `post_frame` of a v1 SCOD clip entry."""

    frame_number: int
    clip_frame_number: int
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    bbox: list[InBox] | None = None


class V1Clip(_In):
    """One `clips[]` row of v1 `fho_scod_{train,val}.json`: one interaction."""

    video_uid: str = Field(min_length=1)
    clip_uid: str = Field(min_length=1)
    clip_id: str | int | None = None
    clip_parent_start_frame: int
    clip_parent_end_frame: int | None = None
    pre_frame: V1Frame | None = None
    pnr_frame: V1Frame | None = None
    post_frame: V1Frame | None = None
