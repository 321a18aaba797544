from __future__ import annotations

import pytest

from mpi_data.shards.validate import validate
from tests.autolabel.dataset import build_source


@pytest.fixture(scope="session")
def source(tmp_path_factory):
    out = build_source(tmp_path_factory.mktemp("src") / "build")
    report = validate(out)
    assert report.ok, dict(report.errors)
    return out


@pytest.fixture(scope="session")
def tiny_vlm(tmp_path_factory):
    from tests.autolabel.tiny_models import build_tiny_llava

    return build_tiny_llava(tmp_path_factory.mktemp("models") / "tiny-llava")


@pytest.fixture(scope="session")
def tiny_captioner(tmp_path_factory):
    from tests.autolabel.tiny_models import build_tiny_blip

    return build_tiny_blip(tmp_path_factory.mktemp("models") / "tiny-blip")


@pytest.fixture(scope="session")
def tiny_detector(tmp_path_factory):
    from tests.autolabel.tiny_models import build_tiny_owlvit

    return build_tiny_owlvit(tmp_path_factory.mktemp("models") / "tiny-owlvit")
