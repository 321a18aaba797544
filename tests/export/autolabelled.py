"""A small autolabel build: the autolabel tests' source records with an auto caption beside each human one, a
detector's box beside the human ones in the trans frame, and the `lineage` entry of an autolabel index."""

from __future__ import annotations

import json
from pathlib import Path

from mpi_data.records import Box
from mpi_data.shards.writer import Sample, parquet_name, write_parquet_shard
from tests.autolabel.dataset import make_sample

SOURCE = "auto:owlv2-test"
CAPTIONS = "auto:tiny-vlm@0123abcd"


def build_autolabelled(out: Path, n: int = 4) -> Path:
    samples = []
    for i in range(n):
        s = make_sample(i, "train")
        rec = s.record
        auto = Box(object_type="object_of_change", noun="cup", noun_readable="cup", x0=5, y0=6, x1=30.5, y1=33.25,
                   source=SOURCE, score=0.25 + i / 10)
        text = rec.text.model_copy(update={"auto_caption": f"a hand lifts cup {i}", "auto_caption_source": CAPTIONS})
        trans = rec.trans.model_copy(update={"boxes": [*rec.trans.boxes, auto]})
        samples.append(Sample(rec.model_copy(update={"text": text, "trans": trans}), s.images))
    out.mkdir(parents=True)
    shard = write_parquet_shard(out, parquet_name("train", 0, 1), "train", samples)
    index = {"schema_version": "1", "created_by": "mpi-data test", "recipe": {"test": True}, "sources": [],
             "totals": {"actions_read": n, "accepted": n, "rejected": 0, "rejected_by_reason": {}},
             "shards": [shard.to_json()], "lineage": {"parent": "src", "autolabel": {"model": "tiny-vlm"}}}
    (out / "index.json").write_text(json.dumps(index, indent=1))
    from mpi_data.records import Reject
    from mpi_data.shards.tables import write_records

    write_records(out / "rejects.parquet", Reject, [])
    return out
