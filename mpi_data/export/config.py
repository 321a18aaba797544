"""Settings of the exports, and their error (pydantic and the error base only: the CLI reads these at start)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from mpi_data.errors import UserError


class ExportError(UserError):
    """An export that cannot be made as asked (a destination that holds something else, a dataset of that name that
    mpi-data did not make)."""


class FiftyOneExport(BaseModel):
    """A build as a FiftyOne dataset (`mpi-data export --format fiftyone`, `mpi-data view`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    out: str = Field(description="the build: a folder or a URL (s3://bucket/prefix)")
    name: str | None = Field(None, min_length=1, description="the FiftyOne dataset's name")
    root: str | None = Field(None, description="the Ego4D root the build was made from: its rejects' frames are "
                             "read from there (without it, no reject carries frames)")
    media: Path | None = Field(None, description="folder for the images FiftyOne shows")
    overwrite: bool = Field(False, description="replace a dataset of that name that mpi-data did not export")
