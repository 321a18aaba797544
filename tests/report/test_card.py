"""The dataset card's load hint is real code: run as written from the card's folder, it loads every shard."""

from __future__ import annotations

import os
import re

import pyarrow.parquet as pq

from mpi_data.report.card import load_hint


def _card_code(out) -> str:
    card = (out / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", card, flags=re.S)
    assert len(blocks) == 1, card
    return blocks[0]


def test_card_code_loads_every_split_of_both_formats(builds, tmp_path):
    out = builds("clips")
    code = _card_code(out)
    assert "..N}" not in code
    manifest = pq.read_table(out / "manifest.parquet").to_pylist()
    want = {}
    for r in manifest:
        want[r["split"]] = want.get(r["split"], 0) + 1
    assert set(want) == {"train", "val"}
    scope: dict = {}
    cwd = os.getcwd()
    os.chdir(out)
    try:
        exec(code, scope)
        got_wds = {split: sum(1 for _ in scope[split]) for split in want}
    finally:
        os.chdir(cwd)
    ds = scope["ds"]
    assert {k: len(v) for k, v in ds.items()} == want  # split names as in the `split` column: no "validation"
    assert got_wds == want


def test_wds_pattern_spans_the_real_shard_numbers():
    shards = [{"file": f"wds/train-{i:06d}.tar"} for i in range(4)] + [{"file": "wds/val-000000.tar"},
                                                                        {"file": "parquet/val-00000-of-00001.parquet"}]
    code = "\n".join(load_hint(shards))
    assert 'webdataset.WebDataset("wds/train-{000000..000003}.tar"' in code
    assert 'webdataset.WebDataset("wds/val-000000.tar"' in code
    assert '"val": "parquet/val-*.parquet"' in code and '"train"' not in code.split("data_files=")[1].split(")")[0]
