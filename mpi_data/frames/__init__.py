"""Frame stage: frame-exact decoding, crop/resize, box transforms, image encoding."""

from mpi_data.frames.decode import (
    DecodeStats,
    FrameFailure,
    VideoError,
    VideoInfo,
    decode_frames,
    probe_video,
)
from mpi_data.frames.encode import decode_image, encode_image
from mpi_data.frames.geometry import (
    crop_resize,
    output_size,
    plan_crop,
    rotate_box,
    rotate_image,
    transform_box,
    transform_record_box,
)

__all__ = [
    "DecodeStats",
    "FrameFailure",
    "VideoError",
    "VideoInfo",
    "crop_resize",
    "decode_frames",
    "decode_image",
    "encode_image",
    "output_size",
    "plan_crop",
    "probe_video",
    "rotate_box",
    "rotate_image",
    "transform_box",
    "transform_record_box",
]
