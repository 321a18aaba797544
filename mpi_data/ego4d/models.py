"""Pydantic models of the Ego4D FHO annotation rows the reader uses.

The rule: strict only on what a sample is made of. Required, typed and never coerced ("1" is not 1): the uids, the
flags that decide acceptance (`is_rejected`, `is_invalid_annotation`, `is_valid_action`, `redacted`), `frames[]`
with `frame_type`, `frame_number`, `clip_frame_number` and `boxes`, the boxes' `object_type` and `bbox`, the
interval's frame bounds (`clip_parent_start_frame`, `clip_parent_end_frame`), the v1 keyframe entries. A required
field may be nullable where null has a meaning the rules decide on (`frames: null` is `no_frames`, `boxes: null` is
no box).

Every other field is optional and nullable: `null` and absent both mean "not known", and the field is read where it is
present (type-checked then). Video size and fps are typed strictly but may be null: they then come from
`ego4d.json`, and an action without them is `missing_metadata`. Keys the models do not declare are ignored without
being validated: real files carry many (`_pre_boxes`, `_post_boxes`, `_structured_noun`, `warnings`, `rotation`,
`clip_critical_frames`, ...) and new ones appear between releases.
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
    boxes: list[InBox] | None


class NarratedAction(_In):
    """One `narrated_actions[]` row of v2 `fho_main.json`."""

    uid: str = Field(min_length=1)
    is_rejected: bool
    is_invalid_annotation: bool
    is_valid_action: bool
    frames: list[InFrame] | None
    reject_reason: str | None = None
    stage: str | None = None
    narration_text: str | None = None
    structured_verb: str | None = None
    freeform_verb: str | None = None
    critical_frames: dict[str, int | None] | None = None  # `contact_frame` is null in about half of real actions


class Interval(_In):
    """One `annotated_intervals[]` row, without its actions (those are validated one by one)."""

    clip_uid: str = Field(min_length=1)
    clip_parent_start_frame: int
    clip_parent_end_frame: int
    redacted: bool
    narrated_actions: list[object]
    clip_id: str | int | None = None


class VideoMetadata(_In):
    fps: float | None = Field(None, gt=0)
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)
    num_frames: int | None = Field(None, ge=0)


class Video(_In):
    """One `videos[]` row of v2 `fho_main.json`, without its intervals."""

    video_uid: str = Field(min_length=1)
    annotated_intervals: list[object]
    video_metadata: VideoMetadata | None = None


class V1Frame(_In):
    """`pre_frame` / `pnr_frame` / `post_frame` of a v1 SCOD clip entry."""

    frame_number: int
    clip_frame_number: int
    bbox: list[InBox] | None
    width: int | None = Field(None, gt=0)
    height: int | None = Field(None, gt=0)


class V1Clip(_In):
    """One `clips[]` row of v1 `fho_scod_{train,val}.json`: one interaction."""

    video_uid: str = Field(min_length=1)
    clip_uid: str = Field(min_length=1)
    clip_parent_start_frame: int
    clip_parent_end_frame: int
    pre_frame: V1Frame | None
    pnr_frame: V1Frame | None
    post_frame: V1Frame | None
    clip_id: str | int | None = None
