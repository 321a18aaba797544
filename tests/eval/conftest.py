"""Fixtures of the Meta-World tests: skip (with the reason) where headless rendering cannot start, except on CI."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session")
def metaworld():
    """The imported `metaworld` module; on CI a machine that cannot render fails the tests instead of skipping."""
    from mpi_data.eval.metaworld import RenderingUnavailable, import_metaworld

    try:
        return import_metaworld()
    except RenderingUnavailable as err:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"Meta-World cannot render here: {err}")
