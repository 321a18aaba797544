"""The `ingest` stage: annotations -> manifest and rejects (and, in later steps, frames and shards).

`ingest(cfg, out)` reads every annotation file, writes `OUT/manifest.parquet`, `OUT/rejects.parquet` and
`OUT/index.json`, and returns the counts. Nothing appears under a final name unless the whole read succeeded.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from mpi_data import __version__
from mpi_data.ego4d.layout import find_annotations
from mpi_data.ego4d.reader import Ego4DReader, ReadStats, SourceFile
from mpi_data.io import write_json_atomic
from mpi_data.records import SCHEMA_VERSION, IngestConfig, Reject, TripletRecord
from mpi_data.shards.tables import ParquetRecordWriter

MANIFEST = "manifest.parquet"
REJECTS = "rejects.parquet"
INDEX = "index.json"


@dataclass
class IngestResult:
    out: Path
    stats: ReadStats
    sources: list[SourceFile]
    notes: list[str]


def annotation_files(cfg: IngestConfig) -> tuple[list[Path], list[str]]:
    if cfg.annotations:
        return [Path(p) for p in cfg.annotations], []
    files, note = find_annotations(Path(cfg.root))
    return files, [note] if note else []


def ingest(cfg: IngestConfig, out: Path, progress: Callable[[str, int, int], None] | None = None) -> IngestResult:
    """Read the annotations of `cfg` and write the manifest, the rejects and the index to `out`.

    `progress(file, bytes_read, file_size)` is called as files are read.
    """
    out = Path(out)
    files, notes = annotation_files(cfg)
    reader = Ego4DReader(cfg)
    manifest = ParquetRecordWriter(out / MANIFEST, TripletRecord)
    rejects = ParquetRecordWriter(out / REJECTS, Reject)
    try:
        for path in files:
            size = path.stat().st_size if path.exists() else 0
            cb = (lambda n, p=path, s=size: progress(str(p), n, s)) if progress else None
            for item in reader.read(path, progress=cb):
                (manifest if isinstance(item, TripletRecord) else rejects).write(item)
        reader.stats.check()
    except BaseException:
        manifest.abort()
        rejects.abort()
        raise
    manifest.close()
    rejects.close()
    stats = reader.stats
    index = {
        "schema_version": SCHEMA_VERSION,
        "created_by": f"mpi-data {__version__}",
        "recipe": {"ingest": cfg.model_dump(mode="json", exclude={"root", "annotations"})},
        "sources": [asdict(s) for s in reader.sources],
        "totals": {
            "actions_read": stats.items_read,
            "accepted": stats.accepted,
            "rejected": sum(stats.rejected.values()),
            "rejected_by_reason": dict(sorted(stats.rejected.items())),
            "warnings": dict(sorted(stats.warnings.items())),
        },
        "files": {"manifest": MANIFEST, "rejects": REJECTS},
        "shards": [],
    }
    write_json_atomic(out / INDEX, index)
    return IngestResult(out, stats, reader.sources, notes)
