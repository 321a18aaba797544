"""The transformers backend with tiny random models built in the tests: modes, fraction, provenance, batching,
cached answers, resume after a kill, and a complete build that `validate` accepts."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from huggingface_hub import DatasetCard

from mpi_data.autolabel import AutolabelConfig, autolabel, in_fraction
from mpi_data.autolabel.backend import Answer, CaptionRequest
from mpi_data.autolabel.captions import Failure
from mpi_data.autolabel.local import TransformersCaptioner
from mpi_data.outputs import OutputExists
from mpi_data.records import TripletRecord
from mpi_data.shards.index import BadIndex
from mpi_data.shards.read import read_parquet_shard, read_wds_shard
from mpi_data.shards.tables import read_records
from mpi_data.shards.validate import validate
from tests.autolabel.dataset import NO_CAPTION, N

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models run faster on one thread than on two
    yield
    torch.set_num_threads(n)


def records(folder: Path) -> dict[str, TripletRecord]:
    return {r.sample_id: r for r in read_records(folder / "manifest.parquet", TripletRecord)}


def config(source, out, model, **kw) -> AutolabelConfig:
    kw.setdefault("batch_size", 4)
    return AutolabelConfig(src=source, out=out, model=str(model), device="cpu", dtype="float32", max_new_tokens=8,
                           **kw)


def files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and ".work" not in p.parts}


def assert_valid(out: Path) -> None:
    report = validate(out)
    assert report.ok, dict(report.errors)


def test_modes_fraction_provenance_and_cached_answers(source, tiny_vlm, tmp_path, monkeypatch):
    from transformers import LlavaForConditionalGeneration

    batches = []
    generate = LlavaForConditionalGeneration.generate

    def spy(self, *args, **kwargs):
        batches.append(kwargs["input_ids"].shape[0])
        return generate(self, *args, **kwargs)

    monkeypatch.setattr(LlavaForConditionalGeneration, "generate", spy)
    parent = records(source)
    out = tmp_path / "out"

    # replace: every sample captioned in batches of 4, the auto caption active, the human one kept
    r = autolabel(config(source, out, tiny_vlm, mode="replace"))
    assert batches == [4, 4, 4, 2] and (r.computed, r.cached) == (N, 0)
    tag = r.caption_source
    assert tag.startswith("auto:tiny-llava@") and r.captions_written == N and not r.failures
    assert r.captions_by_source == {tag: N}
    assert_valid(out)
    replaced = records(out)
    captions = {}
    for sid, rec in replaced.items():
        old = parent[sid]
        assert rec.text.caption == rec.text.auto_caption and rec.text.caption
        assert rec.text.caption_source == rec.text.auto_caption_source == tag
        assert rec.text.human_caption == old.text.human_caption and rec.text.narration == old.text.narration
        assert rec.model_copy(update={"text": old.text}) == old  # nothing but the text changed
        captions[sid] = rec.text.caption
    # the shards carry the same records as the manifest, images untouched, shard names and order kept
    src_index, out_index = (json.loads((f / "index.json").read_text()) for f in (source, out))
    assert [s["file"] for s in out_index["shards"]] == [s["file"] for s in src_index["shards"]]
    for s, t in zip(src_index["shards"], out_index["shards"], strict=True):
        read = read_parquet_shard if s["format"] == "parquet" else read_wds_shard
        a, b = read(source / s["file"]), read(out / t["file"])
        assert [x.sample_id for x, _ in a] == [y.sample_id for y, _ in b]
        assert [im for _, im in a] == [im for _, im in b] and [y for y, _ in b] == [replaced[y.sample_id] for y, _ in b]
    lineage = out_index["lineage"]
    assert lineage["parent"] == str(source.resolve())
    assert lineage["prompt_sha256"].startswith(tag.split("@")[1]) and lineage["autolabel"]["mode"] == "replace"
    assert out_index["totals"] == src_index["totals"] and out_index["recipe"] == src_index["recipe"]
    assert (out / "rejects.parquet").read_bytes() == (source / "rejects.parquet").read_bytes()
    assert "tiny-llava" in (out / "README.md").read_text()
    card = DatasetCard.load(out / "README.md").data  # the Hub header, with the child's own shards and size
    assert card.license == "other" and card.size_categories == ["n<1K"] and card.configs[0]["data_files"]
    splits = out_index["totals"]["by_split"]
    assert out_index["files"]["shard_lists"] == {split: f"{split}.wids.json" for split in splits}

    # add: same answers from the cache, stored as auto_caption; the human caption stays active
    batches.clear()
    r = autolabel(config(source, out, tiny_vlm, mode="add", overwrite=True))
    assert batches == [] and (r.computed, r.cached) == (0, N)
    for sid, rec in records(out).items():
        old = parent[sid]
        assert (rec.text.caption, rec.text.caption_source) == (old.text.caption, old.text.caption_source)
        assert (rec.text.auto_caption, rec.text.auto_caption_source) == (captions[sid], tag)
    assert r.captions_by_source == {"human": N - len(NO_CAPTION), "none": len(NO_CAPTION)}
    assert_valid(out)

    # fill-missing: only samples without a caption
    r = autolabel(config(source, out, tiny_vlm, mode="fill-missing", overwrite=True))
    missing = {f"v2_s{i:03d}" for i in NO_CAPTION}
    assert r.caption_targets == len(missing) and r.computed == 0
    for sid, rec in records(out).items():
        if sid in missing:
            assert (rec.text.caption, rec.text.caption_source) == (captions[sid], tag)
        else:
            assert rec == parent[sid]
    assert r.captions_by_source == {"human": N - len(missing), tag: len(missing)}
    assert_valid(out)

    # fraction: a deterministic subset, the rest left as it was
    r = autolabel(config(source, out, tiny_vlm, mode="replace", fraction=0.5, overwrite=True))
    chosen = {sid for sid in parent if in_fraction(sid, 0.5)}
    assert 0 < len(chosen) < N and r.caption_targets == len(chosen) and r.computed == 0
    assert {sid for sid, rec in records(out).items() if rec.text.caption_source == tag} == chosen
    assert json.loads((out / "index.json").read_text())["lineage"]["autolabel"]["fraction"] == 0.5
    assert_valid(out)


RUN_AND_DIE = """
import json, os, signal, sys
from mpi_data.autolabel import AutolabelConfig, autolabel
cfg = AutolabelConfig.model_validate_json(sys.argv[1])
kill_at = int(sys.argv[2])
def progress(done, total):
    if done >= kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
autolabel(cfg, progress=progress)
"""


def test_resume_after_kill_recomputes_only_the_rest(source, tiny_vlm, tmp_path):
    out, ref = tmp_path / "resumed", tmp_path / "uninterrupted"
    cfg = config(source, out, tiny_vlm, mode="replace", batch_size=2)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", RUN_AND_DIE, cfg.model_dump_json(), "4"], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert not (out / "index.json").exists() and (out / ".work" / "key.json").exists()
    [cache] = (out / ".work" / "cache").glob("captions-*.jsonl")
    assert len(cache.read_text().splitlines()) == 4

    ticks = []
    r = autolabel(cfg, progress=lambda d, t: ticks.append(d))
    assert (r.computed, r.cached) == (N - 4, 4) and ticks[0] == 4 and ticks[-1] == N
    assert_valid(out)
    autolabel(config(source, ref, tiny_vlm, mode="replace", batch_size=2))
    assert files(out) == files(ref)  # same bytes as a run that was never interrupted

    again = autolabel(cfg)  # finished: nothing to do
    assert again.up_to_date and again.computed == 0 and again.captions_written == r.captions_written
    assert files(out) == files(ref)

    # killed while writing shards: labels complete, some shards on disk, no index yet
    lineage = json.loads((out / "index.json").read_text())["lineage"]
    key = {"parent_index_sha256": lineage["parent_index_sha256"], "autolabel": lineage["autolabel"],
           "layout": lineage["layout"]}
    (out / ".work" / "key.json").write_text(json.dumps(key))
    (out / ".work" / "labels.done").write_text("{}")
    for name in ("index.json", "manifest.parquet", "wds/train-000001.tar", "parquet/val-00000-of-00001.parquet"):
        (out / name).unlink()
    (out / "wds" / ".train-000001.tar.tmp-99999").write_bytes(b"half a tar")
    r = autolabel(cfg)
    assert not r.up_to_date and r.computed == 0
    assert files(out) == files(ref)
    with pytest.raises(OutputExists, match="overwrite"):
        autolabel(config(source, out, tiny_vlm, mode="add", batch_size=2))


def test_output_folder_rules(source, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputExists, match="not empty"):
        autolabel(config(source, foreign, "unused"))
    with pytest.raises(ValueError, match="new folder"):
        autolabel(config(source, source, "unused"))
    with pytest.raises(BadIndex, match="not a finished mpi-data build"):
        autolabel(config(tmp_path / "nothing", tmp_path / "o", "unused"))
    assert not (tmp_path / "o").exists()


@pytest.mark.filterwarnings("ignore:`max_length` is ignored")
def test_model_without_chat_template_takes_side_by_side(source, tiny_captioner, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="side-by-side"):
        autolabel(config(source, out, tiny_captioner, image_mode="pair"))
    # the failed start wrote nothing but its key: the corrected config starts over without --overwrite
    r = autolabel(config(source, out, tiny_captioner, image_mode="side-by-side"))
    assert r.caption_targets == len(NO_CAPTION) and r.caption_source.startswith("auto:tiny-blip@")
    assert r.captions_written + len(r.failures) == len(NO_CAPTION)
    assert_valid(out)


def test_a_failing_batch_costs_only_its_bad_sample():
    cap = TransformersCaptioner.__new__(TransformersCaptioner)
    cap.batch_size = 3

    def generate(batch):
        if any(r.sample_id == "bad" for r in batch):
            raise RuntimeError("CUDA out of memory")
        return [f"caption of {r.sample_id}" for r in batch]

    cap._generate = generate
    reqs = [CaptionRequest(s, "p", b"", b"") for s in ("a", "bad", "c", "d")]
    got = {r.sample_id: a for r, a in cap.stream(reqs)}
    assert got["a"] == Answer(text="caption of a") and got["d"].text == "caption of d"
    assert got["bad"].error == Failure.model_error and "out of memory" in got["bad"].detail


@pytest.mark.parametrize("name", ["../../../x/s/src/parquet/train-00000-of-00001.parquet", "/etc/passwd"])
def test_an_index_naming_files_outside_the_parent_is_refused_before_anything_is_written(source, tmp_path, name):
    src = tmp_path / "x" / "s" / "src"
    shutil.copytree(source, src)
    index = json.loads((src / "index.json").read_text())
    index["shards"][0]["file"] = name
    (src / "index.json").write_text(json.dumps(index))
    out = tmp_path / "a" / "b" / "c" / "out"
    before = sorted(p for p in tmp_path.rglob("*"))
    with pytest.raises(BadIndex, match=r"index.json: shards\.0: .*not a plain name"):
        autolabel(config(src, out, "unused"))
    assert sorted(p for p in tmp_path.rglob("*")) == before
