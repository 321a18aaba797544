from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from av.video.frame import PictureType

from tests.conftest import SMALL, SynthRoot  # noqa: F401  (the session `synth` fixture lives there)


def decode(path: Path, wanted: set[int] | None = None) -> tuple[dict[int, np.ndarray], list[tuple[int, float, str, bool]]]:
    """Decode a video: RGB images of the wanted frames (by pts) and (pts, time, pict_type, key_frame) of every frame."""
    images: dict[int, np.ndarray] = {}
    info: list[tuple[int, float, str, bool]] = []
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        for frame in c.decode(stream):
            kind = PictureType(int(frame.pict_type)).name
            info.append((int(frame.pts), float(frame.time), kind, bool(frame.key_frame)))
            if wanted is None or frame.pts in wanted:
                images[int(frame.pts)] = frame.to_ndarray(format="rgb24")
    return images, info


@pytest.fixture(scope="session")
def decoded_videos(synth: SynthRoot) -> dict[str, tuple[dict[int, np.ndarray], list[tuple[int, float, str, bool]]]]:
    """Per video uid: decoded keyframes (every truth keyframe plus a sample) and per-frame info."""
    wanted: dict[str, set[int]] = {v["video_uid"]: set(range(0, v["num_frames"], 97)) for v in synth.truth["videos"]}
    for rows in synth.truth["annotation_files"].values():
        for a in rows["accepted"]:
            for f in a["frames"].values():
                wanted[a["video_uid"]].add(f["video_frame"])
    out = {}
    for v in synth.truth["videos"]:
        out[v["video_uid"]] = decode(synth.root / v["file"], wanted[v["video_uid"]])
    return out


@pytest.fixture(scope="session")
def decoder():  # type: ignore[no-untyped-def]
    """The `decode` helper, as a fixture (test modules do not import conftest)."""
    return decode
