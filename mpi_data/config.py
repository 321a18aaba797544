"""One way to make a command's settings: a pydantic model, from a TOML file and dotted overrides.

Every command reads its settings with `load_config(Model, toml, overrides)`: the TOML file (or nothing), then each
override whose value is not None, at its dotted path (`loader.batch_size`, `frames.image_size`), then the model's own
validation. A command line passes every option it has; the ones not given are None and leave the file's value, or the
model's default, in place. A file that cannot be read or a setting that does not validate is a `ConfigError` with one
line naming the file and the field.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from mpi_data.errors import UserError

M = TypeVar("M", bound=BaseModel)


class ConfigError(UserError, ValueError):
    """A settings file that cannot be read, or settings that do not validate."""


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None


def set_dotted(data: dict, dotted: str, value: Any) -> None:
    """`data[a][b][c] = value` for `a.b.c`, making the sections on the way."""
    *parents, key = dotted.split(".")
    node = data
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted!r}: {part!r} is not a section")
    node[key] = value


def merged(path: Path | None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The TOML file's table (empty without one) with the non-None `overrides` set at their dotted paths (a dict
    value is a section: each of its entries is set, not the section replaced)."""
    data = read_toml(path) if path is not None else {}
    for dotted, value in (overrides or {}).items():
        _override(data, dotted, value)
    return data


def _override(data: dict, dotted: str, value: Any) -> None:
    if isinstance(value, Mapping):
        for sub, v in value.items():
            _override(data, f"{dotted}.{sub}", v)
    elif value is not None:
        set_dotted(data, dotted, value)


def validated(model: type[M], data: Mapping[str, Any], where: Path | str | None = None) -> M:
    """`model` from `data`; `ConfigError` with one line per problem, prefixed with `where` (the file)."""
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"{where}: {one_line(e)}" if where else one_line(e)) from None


def load_config(model: type[M], path: Path | None, overrides: Mapping[str, Any] | None = None) -> M:
    """`model` from the TOML file at `path` (None: the defaults) with the dotted `overrides` on top."""
    return validated(model, merged(path, overrides), path)


def one_line(e: ValidationError) -> str:
    """`field.path: message` of the first error (the message alone for the model as a whole), and how many more
    there are."""
    first = e.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{where + ': ' if where else ''}{first['msg'].removeprefix('Value error, ')}{more}"
