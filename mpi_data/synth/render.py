"""Frames in yuv420p (grey background, barcode, solid colour boxes) and their H.264 encoding with PyAV."""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from mpi_data.synth.barcode import draw_barcode_luma
from mpi_data.synth.pixels import grey_to_luma, rgb_to_yuv601

Rect = tuple[int, int, int, int, tuple[int, int, int]]


class Renderer:
    """Renders frame f of one video. Identical pixels for the full video and for every clip cut from it."""

    def __init__(
        self, width: int, height: int, seed: int, video_index: int, texture: bool, draws: dict[int, list[Rect]]
    ) -> None:
        self.W, self.H = width, height
        self.texture = texture
        self.draws = draws
        rng = np.random.default_rng([seed, video_index, 7])
        if texture:
            low = rng.random((max(2, height // 16), max(2, width // 16)))
            tile = cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC)
            tile = 50.0 + 150.0 * (tile - tile.min()) / max(1e-9, float(tile.max() - tile.min()))
            self._tex = np.round(grey_to_luma(np.hstack([tile, tile]))).astype(np.uint8)
            self._noise = [rng.integers(-3, 4, size=(height, width), dtype=np.int16) for _ in range(7)]
        else:
            yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
            grey = 70.0 + 110.0 * (0.6 * xx / max(1, width - 1) + 0.4 * yy / max(1, height - 1))
            self._bg = np.round(grey_to_luma(grey)).astype(np.uint8)
        self._colors: dict[tuple[int, int, int], tuple[int, float, float]] = {}

    def _yuv(self, rgb: tuple[int, int, int]) -> tuple[int, float, float]:
        got = self._colors.get(rgb)
        if got is None:
            y, cb, cr = rgb_to_yuv601(rgb)
            got = (int(round(y)), cb, cr)
            self._colors[rgb] = got
        return got

    def luma(self, f: int) -> np.ndarray:
        """Background luma of frame f (read-only for the static background)."""
        if self.texture:
            off = (2 * f) % self.W
            y = self._tex[:, off : off + self.W].astype(np.int16) + self._noise[f % len(self._noise)]
            return np.clip(y, 16, 235).astype(np.uint8)
        return self._bg

    def frame(self, f: int) -> np.ndarray:
        """The yuv420p frame f as a (H * 3 / 2, W) uint8 array (Y plane, then U, then V)."""
        W, H = self.W, self.H
        buf = np.empty((H * 3 // 2, W), dtype=np.uint8)
        flat = buf.reshape(-1)
        y = buf[:H]
        u = flat[H * W : H * W + (H // 2) * (W // 2)].reshape(H // 2, W // 2)
        v = flat[H * W + (H // 2) * (W // 2) :].reshape(H // 2, W // 2)
        y[:] = self.luma(f)
        draw_barcode_luma(y, f)
        u.fill(128)
        v.fill(128)
        for x0, y0, x1, y1, rgb in self.draws.get(f, ()):
            yl, cb, cr = self._yuv(rgb)
            y[y0:y1, x0:x1] = yl
            cx0, cx1 = x0 // 2, (x1 + 1) // 2
            cy0, cy1 = y0 // 2, (y1 + 1) // 2
            cols = np.arange(cx0, cx1)
            rows = np.arange(cy0, cy1)
            covx = (np.minimum(x1, 2 * cols + 2) - np.maximum(x0, 2 * cols)) / 2.0
            covy = (np.minimum(y1, 2 * rows + 2) - np.maximum(y0, 2 * rows)) / 2.0
            cov = covy[:, None] * covx[None, :]
            u[cy0:cy1, cx0:cx1] = np.round(128.0 + cov * (cb - 128.0)).astype(np.uint8)
            v[cy0:cy1, cx0:cx1] = np.round(128.0 + cov * (cr - 128.0)).astype(np.uint8)
        return buf

    def rgb(self, f: int) -> np.ndarray:
        """Frame f as RGB (what a BT.601 decoder shows before compression), for checks."""
        yuv = self.frame(f)
        return cv2.cvtColor(yuv, cv2.COLOR_YUV2RGB_I420)


def encode(
    path: Path, renderer: Renderer, start: int, end: int, *, fps: int, gop: int, bframes: int, preset: str, crf: int,
    on_frame: Callable[[], None] | None = None,
) -> None:
    """Encode frames [start, end) of the renderer's video into an H.264 mp4 whose frame k shows frame start + k.

    `on_frame` is called after each frame is encoded (progress).

    pts are frame indices in a 1/fps time base (the mp4 track timescale is fps), so frame k is at k / fps seconds.
    One x264 thread, fixed GOP (keyframes every `gop` frames, no scene-cut keyframes), `bframes` B-frames always
    used (b-adapt=0), BT.601 limited range signalled.
    """
    tmp = path.with_name(path.name + ".part")
    params = ":".join(
        [
            f"keyint={gop}",
            f"min-keyint={gop}",
            "scenecut=0",
            f"bframes={bframes}",
            "b-adapt=0",
            "threads=1",
            "lookahead-threads=1",
            "sync-lookahead=0",
            "rc-lookahead=0",
        ]
    )
    with av.open(str(tmp), "w", format="mp4", container_options={"video_track_timescale": str(fps)}) as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width = renderer.W
        stream.height = renderer.H
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        cc = stream.codec_context
        cc.thread_count = 1
        cc.color_range = 1  # MPEG / limited
        cc.colorspace = 6  # SMPTE 170M (BT.601)
        cc.color_primaries = 6
        cc.color_trc = 6
        stream.options = {"preset": preset, "crf": str(crf), "x264-params": params}
        tb = Fraction(1, fps)
        for k, f in enumerate(range(start, end)):
            frame = av.VideoFrame.from_ndarray(renderer.frame(f), format="yuv420p")
            frame.pts = k
            frame.time_base = tb
            for packet in stream.encode(frame):
                container.mux(packet)
            if on_frame is not None:
                on_frame()
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
