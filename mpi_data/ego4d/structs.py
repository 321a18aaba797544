"""msgspec mirrors of the row models in `models.py`, for typed decoding of whole rows straight from bytes.

A row that decodes into these is valid under the pydantic models (same fields, same strictness: no coercion, `bool`
is not an `int`, an `int` is a valid `float`); a row that does not is read again through the pydantic models, which
name the item and the reason. The two must declare the same fields with the same types and defaults
(tests/ego4d/test_reader_fast.py compares them). Here every level is typed at once (an interval's actions, a video's
intervals), where the pydantic models validate one action at a time so that one bad action rejects only itself.
"""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

# yajl (ijson) refuses integers outside int64; msgspec would read them as Python ints
Int = Annotated[int, Meta(ge=-(2**63), le=2**63 - 1)]
Uid = Annotated[str, Meta(min_length=1)]
Positive = Annotated[int, Meta(gt=0, le=2**63 - 1)]
Count = Annotated[int, Meta(ge=0, le=2**63 - 1)]


class _In(msgspec.Struct, frozen=True, gc=False):  # rows hold no cycles: nothing for the collector to track
    pass


class BBox(_In, kw_only=True):
    x: float
    y: float
    width: float
    height: float


class InBox(_In, kw_only=True):
    object_type: str
    structured_noun: str | None = None
    freeform_noun: str | None = None
    instance_number: Int | None = None
    bbox: BBox


class InFrame(_In, kw_only=True):
    frame_number: Int
    clip_frame_number: Int
    frame_type: str
    boxes: list[InBox] | None


class NarratedAction(_In, kw_only=True):
    uid: Uid
    is_rejected: bool
    is_invalid_annotation: bool
    is_valid_action: bool
    frames: list[InFrame] | None
    reject_reason: str | None = None
    stage: str | None = None
    narration_text: str | None = None
    structured_verb: str | None = None
    freeform_verb: str | None = None
    critical_frames: dict[str, Int | None] | None = None


class Interval(_In, kw_only=True):
    clip_uid: Uid
    clip_parent_start_frame: Int
    clip_parent_end_frame: Int
    redacted: bool
    narrated_actions: list[NarratedAction]
    clip_id: str | Int | None = None


class VideoMetadata(_In, kw_only=True):
    fps: Annotated[float, Meta(gt=0)] | None = None
    width: Positive | None = None
    height: Positive | None = None
    num_frames: Count | None = None


class Video(_In, kw_only=True):
    video_uid: Uid
    annotated_intervals: list[Interval]
    video_metadata: VideoMetadata | None = None


class V1Frame(_In, kw_only=True):
    frame_number: Int
    clip_frame_number: Int
    bbox: list[InBox] | None
    width: Positive | None = None
    height: Positive | None = None


class V1Clip(_In, kw_only=True):
    video_uid: Uid
    clip_uid: Uid
    clip_parent_start_frame: Int
    clip_parent_end_frame: Int
    pre_frame: V1Frame | None
    pnr_frame: V1Frame | None
    post_frame: V1Frame | None
    clip_id: str | Int | None = None


V2_ROW = msgspec.json.Decoder(Video)
V1_ROW = msgspec.json.Decoder(V1Clip)
