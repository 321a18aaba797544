"""Small H.264 test videos whose frames carry their own index in their pixels."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

W, H = 160, 128
GRID = 4  # 4 x 4 blocks = 16 bits
BW, BH = W // GRID, H // GRID


def draw_index(index: int) -> np.ndarray:
    """An RGB frame whose 4 x 4 blocks are the bits of ``index`` (white = 1, bit 0 top left, row-major)."""
    img = np.zeros((H, W, 3), np.uint8)
    for b in range(GRID * GRID):
        if (index >> b) & 1:
            r, c = divmod(b, GRID)
            img[r * BH : (r + 1) * BH, c * BW : (c + 1) * BW] = 255
    return img


def read_index(rgb: np.ndarray) -> int:
    """Inverse of ``draw_index`` on a decoded frame (block centres, threshold at mid-grey)."""
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    value = 0
    for b in range(GRID * GRID):
        r, c = divmod(b, GRID)
        block = rgb[r * BH + BH // 4 : (r + 1) * BH - BH // 4, c * BW + BW // 4 : (c + 1) * BW - BW // 4]
        if block.mean() > 128:
            value |= 1 << b
    return value


@dataclass(frozen=True)
class TestVideo:
    path: Path
    num_frames: int  # frame numbers 0 .. num_frames - 1
    present: frozenset[int]  # frame numbers that have a frame (all but dropped ones)
    gop: int


def write_video(
    path: Path,
    num_frames: int = 160,
    *,
    gop: int = 50,
    time_base: Fraction = Fraction(1, 30),
    pts_step: int = 1,
    pts_offset: int = 0,
    drop: tuple[int, ...] = (),
    faststart: bool = False,
    container_format: str | None = None,
    scenecut: bool = True,
) -> TestVideo:
    """libx264 (veryfast, 2 B-frames always placed, GOP ``gop``), 30 fps; frame i has pts offset + i * step.

    With ``scenecut`` x264 may start a group of pictures early where many barcode bits flip at once.
    """
    options = {"movflags": "+faststart"} if faststart else {}
    codec_options = {"preset": "veryfast", "bf": "2", "b_strategy": "0", "g": str(gop), "keyint_min": str(gop)}
    codec_options["crf"] = "20"
    if not scenecut:
        codec_options["sc_threshold"] = "0"
    out = av.open(str(path), "w", format=container_format, options=options)
    stream = out.add_stream("libx264", rate=30, options=codec_options)
    stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
    stream.time_base = time_base
    stream.codec_context.time_base = time_base
    for i in range(num_frames):
        if i in drop:
            continue
        frame = av.VideoFrame.from_ndarray(draw_index(i), format="rgb24")
        frame.pts, frame.time_base = pts_offset + i * pts_step, time_base
        for packet in stream.encode(frame):
            out.mux(packet)
    for packet in stream.encode():
        out.mux(packet)
    out.close()
    return TestVideo(path, num_frames, frozenset(set(range(num_frames)) - set(drop)), gop)


@pytest.fixture(scope="session")
def videos(tmp_path_factory) -> dict[str, TestVideo]:
    d = tmp_path_factory.mktemp("videos")
    return {
        # pts = frame index in a 1/30 time base (the muxer stores it as 1/15360)
        "plain": write_video(d / "plain.mp4"),
        # stream starts at 0.5 s, time base 1/15360
        "late": write_video(d / "late.mp4", time_base=Fraction(1, 15360), pts_step=512, pts_offset=7680),
        # Matroska, millisecond time base: 33/34 ms steps, start at 0.5 s
        "mkv": write_video(d / "ms.mkv", pts_offset=15, container_format="matroska"),
        # frame 57 missing: numbering by timestamp, not by count
        "dropped": write_video(d / "dropped.mp4", drop=(57,)),
    }


@pytest.fixture(scope="session")
def long_gop_video(tmp_path_factory) -> TestVideo:
    return write_video(tmp_path_factory.mktemp("long") / "long.mp4", num_frames=300, gop=250, scenecut=False)
