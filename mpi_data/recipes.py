"""Recipes: TOML files under pipelines/ validated into a `Recipe`, with command-line overrides on top."""

from __future__ import annotations

import tomllib
from pathlib import Path

from mpi_data.records import Recipe


def load_recipe(path: Path | None, *, root: Path, annotations: list[Path], overrides: dict | None = None) -> Recipe:
    """Read `path` (or the defaults), apply the non-None `overrides` per section, and validate."""
    data: dict = {}
    if path is not None:
        with open(path, "rb") as f:
            data = tomllib.load(f)
        unknown = set(data) - {"ingest", "frames", "shards"}
        if unknown:
            raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}; expected ingest, frames, shards")
    sections = {k: dict(data.get(k, {})) for k in ("ingest", "frames", "shards")}
    for section, values in (overrides or {}).items():
        sections[section].update({k: v for k, v in values.items() if v is not None})
    sections["ingest"].update(root=root, annotations=annotations)
    return Recipe.model_validate(sections)
