"""FiftyOne for the export tests: its database, config and media folders in this session's temporary folder (never
a user's ~/.fiftyone), usage tracking off; and the builds the tests export."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import environ

FIFTYONE_DIRS = {"FIFTYONE_DATABASE_DIR": "db", "FIFTYONE_CONFIG_DIR": "config",
                 "FIFTYONE_DEFAULT_DATASET_DIR": "media"}
NAME = "test-build"


@pytest.fixture(scope="session")
def fiftyone_env(tmp_path_factory) -> dict[str, str]:
    """The environment FiftyOne runs in for this session (set in os.environ before FiftyOne is imported, and given
    to the `mpi-data view` process)."""
    base = tmp_path_factory.mktemp("fiftyone")
    env = {k: str(base / v) for k, v in FIFTYONE_DIRS.items()}
    env["FIFTYONE_DO_NOT_TRACK"] = "true"
    with environ(env):
        yield env


@pytest.fixture(scope="session")
def fo(fiftyone_env):
    from mpi_data.export.app import import_fiftyone

    module = import_fiftyone("the export tests")
    assert module.config.database_dir == fiftyone_env["FIFTYONE_DATABASE_DIR"]  # imported after the env was set
    return module


@pytest.fixture(scope="session")
def exported(fo, builds, synth):
    """The synthetic root's build exported as the dataset NAME, with the frames of its rejects read from the root."""
    from mpi_data.export import FiftyOneExport, export_fiftyone

    out = builds("clips")
    result = export_fiftyone(FiftyOneExport(out=str(out), name=NAME, root=str(synth.root)))
    return out, result


def parquet_rows(out: Path) -> dict[str, dict]:
    """The records of a build's Parquet shards, read with pyarrow alone, by sample id (images as bytes)."""
    import pyarrow.parquet as pq

    index = json.loads((Path(out) / "index.json").read_text())
    rows = {}
    for s in index["shards"]:
        if s["format"] == "parquet":
            for row in pq.read_table(Path(out) / s["file"]).to_pylist():
                rows[row["sample_id"]] = row
    return rows
