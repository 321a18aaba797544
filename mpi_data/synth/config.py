"""Configuration of the synthetic Ego4D-format generator."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from mpi_data.synth.barcode import MAX_VALUE

X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")
MIN_GOP = 45 + 10 + 10 + 2  # an action with the shortest spacing (pre_45 .. post_frame) must fit in a GOP


class SynthConfig(BaseModel):
    """What `generate` writes: an Ego4D CLI-layout root with FHO annotations, videos and a ground-truth file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root: Path = Field(description="output root (laid out like the Ego4D CLI writes it)")
    seed: int = Field(0, ge=0, description="seed of everything random: uids, layout, boxes, colours, texture")
    width: int = Field(640, description="frame width in pixels (even, larger than the height)")
    height: int = Field(480, description="frame height in pixels (even)")
    fps: int = Field(30, ge=1, le=240, description="constant frame rate of every video and clip")
    num_videos: int = Field(3, ge=1, description="number of full-scale videos")
    video_seconds: float = Field(60, gt=0, description="length of every full-scale video in seconds")
    gop: int = Field(
        120, description="keyframe interval in frames; longer than any action's span (pre_45 to post_frame)"
    )
    bframes: int = Field(2, ge=0, le=16, description="B-frames between reference frames (0 disables them)")
    clips_per_video: int = Field(2, ge=1, description="clips cut from every video (each starts at a non-zero frame)")
    texture: bool = Field(
        False,
        description="panning, noisy grey texture as background instead of a static gradient: real work for H.264 "
        "(about 1.4 Mbit/s at 640x480 and 3x the encode time)",
    )
    videos: bool = Field(True, description="write the mp4 files (False: annotations and truth only)")
    preset: str = Field(
        "veryfast", description="libx264 preset; `bframes`, the GOP and one thread are forced on top of any preset"
    )
    crf: int = Field(18, ge=0, le=51, description="libx264 constant rate factor")
    workers: int = Field(0, ge=0, description="threads encoding videos in parallel; 0 = one per CPU (output identical)")

    @property
    def num_frames(self) -> int:
        """Frames in every full-scale video."""
        return int(round(self.video_seconds * self.fps))

    @property
    def square_x0(self) -> int:
        """Left column of the central height x height square."""
        return (self.width - self.height) // 2

    @model_validator(mode="after")
    def _check(self) -> SynthConfig:
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be even for yuv420p, got {self.width}x{self.height}")
        if self.height < 96:
            raise ValueError(f"height {self.height} too small: at least 96 pixels for the barcode and boxes")
        if (self.width - self.height) // 2 < 32:
            raise ValueError(
                f"width {self.width} must exceed height {self.height} by at least 64 pixels: an edge case puts a box "
                "mostly outside the central square"
            )
        if self.gop < MIN_GOP:
            raise ValueError(
                f"gop {self.gop} too short: an action spans at least {MIN_GOP - 1} frames, gop must be longer"
            )
        if self.preset not in X264_PRESETS:
            raise ValueError(f"preset {self.preset!r} is not a libx264 preset: {', '.join(X264_PRESETS)}")
        if self.num_frames > MAX_VALUE + 1:
            raise ValueError(
                f"video of {self.num_frames} frames: the 16-bit barcode holds frame indices up to {MAX_VALUE}"
            )
        from mpi_data.synth.plan import check_capacity

        check_capacity(self)
        return self
