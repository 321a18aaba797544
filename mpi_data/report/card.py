"""The dataset card `OUT/README.md`: source, recipe, counts, rejects by reason, shards, a contact sheet."""

from __future__ import annotations

import json
from pathlib import Path

from mpi_data.io import write_bytes_atomic
from mpi_data.report.sheet import contact_sheet, encode_png

SHEET = "contact_sheet.png"


def _wds_pattern(files: list[str]) -> str:
    """`wds/train-{000000..000003}.tar` for consecutive shards of one split, the plain name for a single one."""
    stem = files[0].rsplit("-", 1)[0]
    numbers = sorted(f.rsplit("-", 1)[1].removesuffix(".tar") for f in files)
    if len(numbers) == 1:
        return f"{stem}-{numbers[0]}.tar"
    return f"{stem}-{{{numbers[0]}..{numbers[-1]}}}.tar"


def load_hint(shards: list[dict]) -> list[str]:
    """Markdown lines with Python that loads this build's real shards, by paths relative to the card's folder.

    The `datasets` mapping keeps the build's split names (`train`, `val`): without it `datasets` would call the
    `val-*` files `validation`.
    """
    by_split: dict[str, dict[str, list[str]]] = {}
    for s in shards:
        fmt, name = s["file"].split("/", 1)
        by_split.setdefault(name.split("-", 1)[0], {}).setdefault(fmt, []).append(s["file"])
    lines = ["Load it from the folder that holds this card (the paths are relative to it):", "", "```python"]
    parquet = {split: f"parquet/{split}-*.parquet" for split, f in by_split.items() if "parquet" in f}
    if parquet:
        mapping = ", ".join(f'"{k}": "{v}"' for k, v in parquet.items())
        lines += ["import datasets", f'ds = datasets.load_dataset("parquet", data_files={{{mapping}}})']
    wds = {split: _wds_pattern(f["wds"]) for split, f in by_split.items() if "wds" in f}
    if wds:
        lines.append("import webdataset")
        lines += [f'{split} = webdataset.WebDataset("{pattern}", shardshuffle=False).decode("rgb")'
                  for split, pattern in wds.items()]
    return lines + ["```"]


def render_card(index: dict, has_sheet: bool) -> str:
    t = index["totals"]
    lines = [
        "# mpi-data keyframe-triplet dataset",
        "",
        f"Built by {index['created_by']} (schema version {index['schema_version']}).",
        "",
        "## Source",
        "",
        "| file | dataset | version | bytes | sha256 |",
        "|---|---|---|---|---|",
    ]
    for s in index["sources"]:
        lines.append(f"| `{s['file']}` | {s['dataset']} | {s.get('version')} | {s['bytes']} | `{s['sha256'][:16]}…` |")
    lines += [
        "",
        "## Counts",
        "",
        f"- actions read: {t['actions_read']}",
        f"- accepted: {t['accepted']} ({', '.join(f'{k}: {v}' for k, v in t['by_split'].items()) or 'none'})",
        f"- rejected: {t['rejected']}",
        "",
        "| reject reason | count |",
        "|---|---|",
    ]
    lines += [f"| `{k}` | {v} |" for k, v in t["rejected_by_reason"].items()] or ["| (none) | 0 |"]
    if t["warnings"]:
        lines += ["", "Warnings (details in each record's `notes`): "
                  + ", ".join(f"`{k}` {v}" for k, v in t["warnings"].items())]
    lines += ["", "## Shards", "", "| file | samples | bytes |", "|---|---|---|"]
    lines += [f"| `{s['file']}` | {s['samples']} | {s['bytes']} |" for s in index["shards"]]
    lines += ["", *load_hint(index["shards"]), "", "## Recipe",
        "",
        "```json",
        json.dumps(index["recipe"], indent=1, sort_keys=True),
        "```",
    ]
    if has_sheet:
        lines += ["", "## Contact sheet", "", f"![init | trans | final, boxes by object type]({SHEET})"]
    return "\n".join(lines) + "\n"


def write_card(out: Path, index: dict, samples) -> None:
    out = Path(out)
    if samples:
        write_bytes_atomic(out / SHEET, encode_png(contact_sheet(samples)))
    write_bytes_atomic(out / "README.md", render_card(index, bool(samples)).encode())
