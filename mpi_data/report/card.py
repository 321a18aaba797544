"""The dataset card `OUT/README.md`: source, recipe, counts, rejects by reason, shards, a contact sheet."""

from __future__ import annotations

import json
from pathlib import Path

from mpi_data.io import write_bytes_atomic
from mpi_data.report.sheet import contact_sheet, encode_png

SHEET = "contact_sheet.png"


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
    lines += [
        "",
        "Load with `datasets.load_dataset(\"parquet\", data_dir=\"parquet\")` or "
        "`webdataset.WebDataset(\"wds/train-{000000..N}.tar\").decode(\"rgb\")`.",
        "",
        "## Recipe",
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
