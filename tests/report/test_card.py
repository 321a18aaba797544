"""The dataset card: its YAML header is what the Hugging Face Hub and `datasets` read (splits under the build's own
names, from Parquet, images decoded; the Ego4D license; a size class), and its load hint is real code that runs,
without a warning, from the card's folder.

Whatever loads with `datasets`, `webdataset` or `wids` runs in a child process offline, with its own Hugging Face
cache under the test's folder: nothing reaches the network or the home cache.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import PIL.Image
import pyarrow.parquet as pq
import pytest
from huggingface_hub import DatasetCard

from mpi_data.report.card import (
    EGO4D_LICENSE_LINK,
    EGO4D_LICENSE_NAME,
    data_configs,
    load_hint,
    render_card,
    size_category,
)

# Run as the card's reader runs it, every warning an error; but ResourceWarning, which webdataset 1.0.2 gives for
# each tar it opens (its tar iterator leaves the file to the garbage collector), and which Python hides by default.
RUN_CARD = """
import json, sys, warnings
warnings.simplefilter("error")
warnings.simplefilter("ignore", ResourceWarning)
scope = {}
exec(open(sys.argv[1]).read(), scope)
print(json.dumps({
    "datasets": {k: len(v) for k, v in scope["ds"].items()},
    "image": type(scope["ds"]["train"][0]["init_image"]).__module__,
    "webdataset": {k: sum(1 for _ in scope[k]) for k in scope["ds"]},
    "wids": {k: len(scope[f"{k}_wids"]) for k in scope["ds"]},
    "wids_txt": scope["train_wids"][0][".txt"],
}))
"""

LOAD_FOLDERS = """
import hashlib, json, sys
import datasets, numpy as np
got = {}
for out in sys.argv[1:]:
    ds = datasets.load_dataset(out)
    image = "init_image" if "init_image" in ds[next(iter(ds))].column_names else "init.jpg"
    key = "sample_id" if image == "init_image" else "__key__"
    got[out] = {split: {"rows": len(d), "columns": d.column_names, "ids": list(d[key]),
                        "image": type(d[0][image]).__module__,
                        "pixels": hashlib.sha256(np.asarray(d[0][image]).tobytes()).hexdigest()}
                for split, d in ds.items()}
print(json.dumps(got))
"""


def _offline(tmp_path, script: str, *args, cwd=None) -> dict:
    """Run `script` in a child Python, offline, with a Hugging Face cache under tmp_path; its last line's JSON."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_DATASETS_CACHE": str(tmp_path / "hf" / "datasets"), "WIDS_CACHE": str(tmp_path / "wids"),
           "HF_HUB_DISABLE_TELEMETRY": "1"}
    proc = subprocess.run([sys.executable, "-c", script, *map(str, args)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _card_code(out) -> str:
    card = (out / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", card, flags=re.S)
    assert len(blocks) == 1, card
    return blocks[0]


def _by_split(out) -> dict[str, list[str]]:
    """sample_ids per split, in the manifest's (shard) order."""
    ids: dict[str, list[str]] = {}
    for r in pq.read_table(out / "manifest.parquet", columns=["sample_id", "split"]).to_pylist():
        ids.setdefault(r["split"], []).append(r["sample_id"])
    return ids


def _copy(builds, tmp_path, name: str, keep=lambda shard: True):
    """A copy of the session's build with only the shards `keep` accepts, its index and card made to match."""
    out = tmp_path / name
    shutil.copytree(builds("clips"), out)
    index = json.loads((out / "index.json").read_text())
    for s in index["shards"]:
        if not keep(s):
            (out / s["file"]).unlink()
    index["shards"] = [s for s in index["shards"] if keep(s)]
    splits = {s["split"] for s in index["shards"] if s["format"] == "wds"}
    for split, file in list(index["files"]["shard_lists"].items()):
        if split not in splits:
            (out / file).unlink()
            del index["files"]["shard_lists"][split]
    (out / "index.json").write_text(json.dumps(index))
    (out / "README.md").write_text(render_card(index, True))
    return out


@pytest.fixture
def out(builds, tmp_path):
    return _copy(builds, tmp_path, "out")


def test_card_code_runs_without_warnings_and_loads_every_split_of_every_format(out, tmp_path):
    code = _card_code(out)
    assert "..N}" not in code and "shardshuffle=False" in code
    (tmp_path / "card.py").write_text(code)
    want = {split: len(ids) for split, ids in _by_split(out).items()}
    assert set(want) == {"train", "val"}
    got = _offline(tmp_path, RUN_CARD, tmp_path / "card.py", cwd=out)
    assert got["datasets"] == want  # split names as in the `split` column: no "validation"
    assert got["image"].startswith("PIL.")
    assert got["webdataset"] == want and got["wids"] == want
    first = pq.read_table(out / "parquet/train-00000-of-00001.parquet", columns=["text"]).to_pylist()[0]
    assert got["wids_txt"] == first["text"]["caption"]
    assert sorted(p.name for p in (out / "wds").iterdir()) == ["train-000000.tar", "val-000000.tar"]


def _pixels(out, split: str) -> str:
    """sha256 of the first row's decoded init image in the split's first Parquet shard."""
    path = sorted((out / "parquet").glob(f"{split}-*.parquet"))[0]
    data = pq.read_table(path, columns=["init_image"]).to_pylist()[0]["init_image"]["bytes"]
    return hashlib.sha256(np.asarray(PIL.Image.open(io.BytesIO(data))).tobytes()).hexdigest()


def test_load_dataset_on_the_folder_gives_the_build_splits_from_parquet(builds, tmp_path):
    full = _copy(builds, tmp_path, "full")
    train_only = _copy(builds, tmp_path, "train_only", lambda s: s["split"] == "train")
    tars_only = _copy(builds, tmp_path, "tars_only", lambda s: s["format"] == "wds")
    got = _offline(tmp_path, LOAD_FOLDERS, full, train_only, tars_only)
    ids = _by_split(full)
    for out, splits in ((full, ("train", "val")), (train_only, ("train",))):
        loaded = got[str(out)]
        assert list(loaded) == list(splits)  # the build's own names, never `validation`, and only its own
        for split, d in loaded.items():
            assert d["rows"] == len(ids[split]) and d["ids"] == ids[split]  # the manifest's rows, in its order
            assert "init_image" in d["columns"] and "json" not in d["columns"] and "__key__" not in d["columns"]
            assert d["image"].startswith("PIL.") and d["pixels"] == _pixels(full, split)  # decoded, the same image
    tars = got[str(tars_only)]  # a build without Parquet: its tars, still under the build's split names
    assert {split: d["ids"] for split, d in tars.items()} == ids
    assert {"init.jpg", "json", "txt"} <= set(tars["val"]["columns"]) and tars["val"]["image"].startswith("PIL.")


def test_the_hub_reads_the_card_header(out):
    card = DatasetCard.load(out / "README.md")
    data = card.data.to_dict()
    assert data["license"] == "other"
    assert data["license_name"] == EGO4D_LICENSE_NAME and data["license_link"] == EGO4D_LICENSE_LINK
    assert data["size_categories"] == ["n<1K"]  # the synthetic build's 37 samples
    assert data["configs"] == [{"config_name": "default", "data_files": [
        {"split": "train", "path": "parquet/train-*.parquet"}, {"split": "val", "path": "parquet/val-*.parquet"}]}]
    assert {"robotics", "image-to-text", "object-detection"} == set(data["task_categories"])
    assert "ego4d" in data["tags"] and data["pretty_name"]
    body = card.text
    assert "@inproceedings{zeng2024mpi," in body and "2406.00439" in body and "Learning Manipulation by Predicting" \
        " Interaction" in body
    assert "@inproceedings{grauman2022ego4d," in body and "Ego4D: Around the World in 3,000 Hours" in body
    assert "Use them only if you hold an Ego4D license" in body


@pytest.mark.parametrize(("n", "name"), [(0, "n<1K"), (999, "n<1K"), (1_000, "1K<n<10K"), (9_999, "1K<n<10K"),
                                         (10_000, "10K<n<100K"), (2_500_000, "1M<n<10M"),
                                         (10**12 - 1, "100B<n<1T"), (10**12, "n>1T")])
def test_size_category(n, name):
    assert size_category(n) == name


def test_hint_and_configs_name_the_real_shards():
    shards = [{"file": f"wds/train-{i:06d}.tar", "format": "wds", "split": "train"} for i in range(4)] + [
        {"file": "wds/val-000000.tar", "format": "wds", "split": "val"},
        {"file": "parquet/val-00000-of-00001.parquet", "format": "parquet", "split": "val"}]
    code = "\n".join(load_hint(shards, {"train": "train.wids.json", "val": "val.wids.json"}))
    assert 'webdataset.WebDataset("wds/train-{000000..000003}.tar", shardshuffle=False)' in code
    assert 'webdataset.WebDataset("wds/val-000000.tar", shardshuffle=False)' in code
    assert 'train_wids = wids.ShardListDataset("train.wids.json", localname=str, transformations=decode)' in code
    assert data_configs(shards) == [{"config_name": "default",  # Parquet only, though train has tars alone
                                     "data_files": [{"split": "val", "path": "parquet/val-*.parquet"}]}]
    assert "wids" not in "\n".join(load_hint(shards))
    assert data_configs([]) == [] and "datasets" not in "\n".join(load_hint([]))
