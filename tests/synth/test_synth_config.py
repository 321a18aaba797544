from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from mpi_data.synth import SynthConfig


def test_defaults_and_descriptions() -> None:
    cfg = SynthConfig(root=Path("/tmp/unused"))
    assert (cfg.width, cfg.height, cfg.fps, cfg.num_videos, cfg.video_seconds) == (640, 480, 30, 3, 60)
    assert (cfg.gop, cfg.bframes, cfg.clips_per_video, cfg.seed) == (120, 2, 2, 0)
    for name, field in SynthConfig.model_fields.items():
        assert field.description, f"{name} has no description"
    with pytest.raises(ValidationError):
        cfg.seed = 3  # type: ignore[misc]
    with pytest.raises(ValidationError):
        SynthConfig(root=Path("/tmp/unused"), colour="red")  # type: ignore[call-arg]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": 641}, "even"),
        ({"width": 500, "height": 480}, "exceed height"),
        ({"gop": 40}, "gop"),
        ({"num_videos": 1, "video_seconds": 20}, "too short"),
        ({"num_videos": 2, "video_seconds": 30}, "edge cases"),
        ({"video_seconds": 3000}, "16-bit"),
        ({"preset": "turbo"}, "preset"),
        ({"height": 64, "width": 200}, "too small"),
    ],
)
def test_cross_field_validation(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SynthConfig(root=Path("/tmp/unused"), **kwargs)  # type: ignore[arg-type]


def test_smallest_configs_are_accepted() -> None:
    SynthConfig(root=Path("/tmp/unused"), num_videos=2, video_seconds=40)
    SynthConfig(root=Path("/tmp/unused"), num_videos=1, video_seconds=80)
    SynthConfig(root=Path("/tmp/unused"), num_videos=2, video_seconds=40, width=1920, height=1080, seed=7)
