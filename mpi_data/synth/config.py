"""Configuration of the synthetic worlds: `SynthConfig` (the hand world) and `RobotWorldConfig` (Meta-World episodes),
pure pydantic, so that a command's help and a config check import neither numpy, OpenCV, PyAV nor MuJoCo.

A config is checked against what it would cost before anything is planned or written (`SynthConfig` and
`RobotWorldConfig` both): frame sizes within libx264's (MAX_SIDE, MAX_PIXELS), the plan and the encoders within the
memory this machine has available, and the files within the free space of ROOT's disk (`estimate`). Each refusal is
one line with the estimate and what to change.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")
MIN_GOP = 45 + 10 + 10 + 2  # an action with the shortest spacing (pre_45 .. post_frame) must fit in a GOP
MAX_SIDE = 16384
"""libx264 refuses a frame wider or higher than this (avcodec_open2 fails)."""
MAX_PIXELS = 16384 * 8192
"""The largest frame (width x height) libx264 was seen to encode here; 16384 x 16384 is refused."""
PLAN_BYTES_PER_VIDEO_MINUTE = 4 << 20
"""Memory of the plan and the annotation files it becomes, per minute of video (measured: about 2.5 MB)."""
ANNOTATION_BYTES_PER_VIDEO_MINUTE = 1 << 20
"""Disk of the annotation files, ego4d.json and the truth file per minute of video (measured: about 0.7 MB)."""
ENCODER_BYTES_PER_PIXEL = 96
"""Memory of one encode (renderer and libx264 with its reference frames) per pixel of the frame (measured: 64-83)."""
EPISODE_STEPS = 500
"""The most steps a robot episode records (Meta-World's `max_path_length`, `eval.metaworld.MAX_STEPS`)."""
VIDEO_BYTES_PER_PIXEL = {False: 0.002, True: 0.03}
"""mp4 bytes per pixel per frame, gradient and texture backgrounds (measured at crf 18: 0.0004-0.0007, 0.019)."""


def available_memory() -> int | None:
    """Bytes of memory this machine can give a new job (MemAvailable), None where it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def free_disk(root: Path) -> int | None:
    """Free bytes on the disk that holds `root` (its nearest existing folder), None where it cannot be read."""
    folder = Path(root).absolute()
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB"


def check_budget(what: str, memory: float, disk: float, root: Path, fix: str) -> None:
    """ValueError (one line: the estimate, what there is, and `fix`) when the job needs more memory than is
    available or more disk than ROOT's disk has free."""
    have = available_memory()
    if have is not None and memory > have:
        raise ValueError(f"{what} needs about {_gb(memory)} of memory, this machine has {_gb(have)} available; {fix}")
    free = free_disk(root)
    if free is not None and disk > free:
        raise ValueError(f"{what} needs about {_gb(disk)} of disk, the disk of {str(root)[:200]} has {_gb(free)} "
                         f"free; {fix}")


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

    def estimate(self) -> tuple[float, float]:
        """(memory, disk) in bytes this root would take to write: its plan and annotation files, and every encoder
        running at once with the mp4 files of the videos and their clips (at most as many frames again)."""
        minutes = self.num_videos * self.video_seconds / 60
        memory = minutes * PLAN_BYTES_PER_VIDEO_MINUTE
        disk = minutes * ANNOTATION_BYTES_PER_VIDEO_MINUTE
        if self.videos:
            encoders = min(self.workers or os.cpu_count() or 1, self.num_videos * (1 + self.clips_per_video))
            memory += encoders * ENCODER_BYTES_PER_PIXEL * self.width * self.height
            frames = 2 * self.num_videos * self.num_frames
            disk += frames * self.width * self.height * VIDEO_BYTES_PER_PIXEL[self.texture]
        return memory, disk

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
        if self.width > MAX_SIDE or self.height > MAX_SIDE or self.width * self.height > MAX_PIXELS:
            raise ValueError(f"frames of {self.width}x{self.height}: libx264 encodes at most {MAX_SIDE} pixels a side "
                             f"and {MAX_SIDE}x{MAX_PIXELS // MAX_SIDE} in all")
        if self.gop < MIN_GOP:
            raise ValueError(
                f"gop {self.gop} too short: an action spans at least {MIN_GOP - 1} frames, gop must be longer"
            )
        if self.preset not in X264_PRESETS:
            raise ValueError(f"preset {self.preset!r} is not a libx264 preset: {', '.join(X264_PRESETS)}")
        from mpi_data.synth.barcode import MAX_VALUE

        if self.num_frames > MAX_VALUE + 1:
            raise ValueError(
                f"video of {self.num_frames} frames: the 16-bit barcode holds frame indices up to {MAX_VALUE}"
            )
        memory, disk = self.estimate()
        check_budget(f"a root of {self.num_videos} video(s) of {self.video_seconds:g} s at {self.width}x{self.height}",
                     memory, disk, self.root, "use fewer, shorter or smaller videos")
        from mpi_data.synth.plan import check_capacity

        check_capacity(self)
        return self


# ---- the robot world -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TaskSpec:
    body: str  # the task object's body in Meta-World's scene
    verb: str
    noun: str
    verbs: str  # third person: "#C C opens the door"


TASKS: dict[str, TaskSpec] = {
    "door-open-v3": TaskSpec("door_link", "open", "door", "opens"),
    "button-press-v3": TaskSpec("button", "press", "button", "presses"),
    "faucet-open-v3": TaskSpec("faucet_link2", "turn", "faucet", "turns"),
    "coffee-push-v3": TaskSpec("obj", "push", "mug", "pushes"),
    "pick-place-v3": TaskSpec("obj", "pick", "puck", "picks"),
    "push-v3": TaskSpec("obj", "push", "puck", "pushes"),
    "sweep-into-v3": TaskSpec("obj", "sweep", "block", "sweeps"),
    "peg-insert-side-v3": TaskSpec("peg", "insert", "peg", "inserts"),
    "dial-turn-v3": TaskSpec("dial", "turn", "dial", "turns"),
    "stick-push-v3": TaskSpec("stick", "push", "stick", "pushes"),
    "basketball-v3": TaskSpec("bsktball", "pick", "ball", "picks"),
}
"""The robot world's tasks: each one's object, and the words of its narration. None is an evaluation task."""


class RobotWorldConfig(BaseModel):
    """What `write_robot_world` writes: an Ego4D-layout root of Meta-World interaction episodes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root: Path = Field(description="output root (laid out like the Ego4D CLI writes it)")
    tasks: tuple[str, ...] = Field(tuple(TASKS), min_length=1, description="Meta-World v3 tasks to record "
                                   "(default: all of the robot world's, none of them an evaluation task)")
    episodes: int = Field(20, ge=1, le=1000, description="episodes per task: episode e starts from MT1 start "
                          "position e % 50 of MT1 seed `seed` + e // 50 (MT1 makes 50 per seed)")
    noise: float = Field(0.1, ge=0.0, le=1.0, description="standard deviation of the Gaussian noise added to each "
                         "scripted action (actions are clipped to [-1, 1])")
    seed: int = Field(0, ge=0, description="seed of the action noise and of MT1's start positions")
    camera: str = Field("corner", min_length=1, description="Meta-World camera (the evaluation's default)")
    size: int = Field(224, ge=32, le=1024, description="frame side in pixels (even)")
    pre_steps: int = Field(15, ge=1, le=100, description="steps between pre_frame and the contact (pnr_frame)")
    tail_steps: int = Field(5, ge=0, le=100, description="steps recorded after success, past post_frame")
    appearance: Literal["default", "random"] = Field(
        "default", description="Meta-World's own look for every episode (default), or random looks (lights, floor, "
        "table and wall colours, a distractor on the table) for about four episodes in five, drawn per episode from "
        "a stream disjoint from the evaluation's (eval/appearance.py)")
    render: Literal["every", "keyframes"] = Field(
        "every", description="render every frame (every), or only each clip's pre, pnr and post frame, every other "
        "frame repeating the last one rendered (keyframes: what ingest reads, for about a tenth of the CPU)")

    @field_validator("tasks", mode="before")
    @classmethod
    def _listed(cls, v):
        return tuple(t for t in v.split(",") if t) if isinstance(v, str) else v

    @field_validator("tasks")
    @classmethod
    def _known_and_held_out(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        from mpi_data.eval.config import PAPER_TASKS

        unknown = [t for t in v if t not in TASKS]
        if unknown:
            raise ValueError(f"task(s) {unknown} are not in the robot world; its tasks are {sorted(TASKS)}")
        assert not set(TASKS) & set(PAPER_TASKS), "the robot world must not hold an evaluation task"
        return v

    @field_validator("size")
    @classmethod
    def _even(cls, v: int) -> int:
        if v % 2:
            raise ValueError(f"size {v} must be even (yuv420p video)")
        return v

    def estimate(self) -> tuple[float, float]:
        """(memory, disk) in bytes, at most: one episode's frames held (up to Meta-World's 500 steps) with its
        encoder, and every episode's mp4."""
        steps, pixels = EPISODE_STEPS + 1, self.size * self.size
        memory = steps * pixels * 3 + ENCODER_BYTES_PER_PIXEL * pixels
        disk = len(self.tasks) * self.episodes * steps * pixels * VIDEO_BYTES_PER_PIXEL[self.appearance == "random"]
        return memory, disk

    @model_validator(mode="after")
    def _affordable(self) -> RobotWorldConfig:
        memory, disk = self.estimate()
        check_budget(f"{len(self.tasks)} task(s) x {self.episodes} episode(s) at {self.size}x{self.size}", memory,
                     disk, self.root, "use fewer episodes or a smaller size")
        return self
