"""index.json is read one way: malformed indexes and shard paths outside the build are refused with one line, and
`validate` reports them as a failed check, with the checks that could not run saying so."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from mpi_data.shards.index import BadIndex, CorruptShard, read_index
from mpi_data.shards.read import read_samples
from mpi_data.shards.validate import CHECKS, validate


@pytest.fixture
def build(builds, tmp_path):
    out = tmp_path / "b" / "out"
    shutil.copytree(builds("clips"), out)
    return out


def edit_index(out, edit) -> None:
    index = json.loads((out / "index.json").read_text())
    edit(index)
    (out / "index.json").write_text(json.dumps(index))


def refused(out) -> str:
    """The one-line refusal of read_index, also reported by validate as the failed index check."""
    with pytest.raises(BadIndex) as e:
        read_index(out)
    message = str(e.value)
    assert "\n" not in message
    report = validate(out)
    assert report.errors["index"] == [message]
    assert set(report.not_run) == set(CHECKS[1:]) and not any(report.errors.get(c) for c in CHECKS[1:])
    return message


@pytest.mark.parametrize("path", [
    "../../../x/s/src/parquet/train-00000-of-00001.parquet",
    "/etc/passwd",
    "parquet/../../outside.parquet",
    "parquet/sub/train.parquet",
    "parquet/.hidden.parquet",
    "wds/train-000000.tar",  # a tar name for a Parquet entry: each format lives in its own folder
    "parquet\\..\\x.parquet",
])
def test_shard_paths_outside_the_builds_folders_are_refused(build, path):
    edit_index(build, lambda ix: ix["shards"][0].update(file=path, format="parquet"))
    message = refused(build)
    assert "shards.0" in message and "not a plain name" in message


def test_a_symlink_that_leaves_the_build_is_refused(build, tmp_path):
    index = read_index(build)
    entry = index.shards[0]
    outside = tmp_path / "elsewhere.bin"
    shutil.copy(build / entry.file, outside)
    (build / entry.file).unlink()
    (build / entry.file).symlink_to(outside)
    message = refused(build)
    assert "shards[0]" in message and "outside the build" in message and entry.file in message


def test_a_shard_folder_that_is_a_symlink_out_of_the_build_is_refused(build, tmp_path):
    moved = tmp_path / "moved-wds"
    shutil.move(build / "wds", moved)
    (build / "wds").symlink_to(moved, target_is_directory=True)
    assert "outside the build's wds/ folder" in refused(build)


@pytest.mark.parametrize("edit, expect", [
    (lambda ix: ix["totals"].pop("actions_read"), "totals.actions_read: Field required"),
    (lambda ix: ix["shards"][1].pop("sha256"), "shards.1.sha256: Field required"),
    (lambda ix: ix.update(shards=5), "shards: Input should be a valid list"),
    (lambda ix: ix.update(totals=None), "totals: Input should be a valid dictionary"),
    (lambda ix: ix["shards"][0].update(samples=-1), "shards.0.samples"),
    (lambda ix: ix["shards"][0].update(sha256="abc"), "shards.0.sha256"),
    (lambda ix: ix["shards"].append(ix["shards"][0]), "listed twice"),
    (lambda ix: ix["totals"].pop("annotations_accepted"), "candidates is given without"),
])
def test_malformed_indexes_are_one_line_errors(build, edit, expect):
    edit_index(build, edit)
    assert expect in refused(build)


def test_an_index_that_is_not_json(build):
    (build / "index.json").write_text('{"shards": [')
    assert "JSONDecodeError" in refused(build)


DEEP = "[" * 100_000 + "]" * 100_000


def _huge(path) -> None:
    """An index.json past MAX_INDEX_BYTES: valid JSON (a build's index, then a long run of spaces), read never."""
    from mpi_data.shards.index import MAX_INDEX_BYTES

    with path.open("r+") as f:
        f.seek(0, 2)
        f.write(" " * (MAX_INDEX_BYTES + 1))


@pytest.mark.parametrize("hostile", ["deep", "huge"])
def test_an_index_too_deep_or_too_large_is_refused_before_it_is_parsed(build, hostile):
    if hostile == "deep":
        (build / "index.json").write_text(DEEP)
        assert "JSON nested deeper than 32 levels at byte 32" in refused(build)
    else:
        _huge(build / "index.json")
        assert "larger than 64 MB" in refused(build)


@pytest.mark.parametrize("hostile", ["deep", "huge"])
@pytest.mark.parametrize("argv", [
    ["validate", "{out}"], ["inspect", "{out}"], ["train", "--shards", "{out}", "--max-steps", "1"],
    ["probe", "--checkpoint", "{tmp}/none.pt", "--shards", "{out}"],
    ["autolabel", "{out}", "{tmp}/al", "--backend", "openai", "--url", "http://127.0.0.1:9", "--model", "m"],
    ["ingest", "{root}", "{out}"],
])
def test_every_reader_of_a_build_refuses_a_hostile_index_in_one_line(build, tmp_path, synth, hostile, argv):
    from typer.testing import CliRunner

    from cli import app

    if hostile == "deep":
        (build / "index.json").write_text(DEEP)
    else:
        _huge(build / "index.json")
    res = CliRunner().invoke(app, [a.format(out=build, tmp=tmp_path, root=synth.root) for a in argv])
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and not isinstance(res.exception, (RecursionError, MemoryError))
    line = [x for x in res.output.splitlines() if "index.json" in x]
    assert line and ("nested deeper than 32" in line[-1] or "larger than 64 MB" in line[-1]), res.output


def test_a_folder_that_is_not_a_build_runs_no_check(tmp_path):
    (tmp_path / "notes.txt").write_text("not a build")
    message = refused(tmp_path)
    assert "not found" in message and "not a finished mpi-data build" in message
    assert validate(tmp_path).checked == {}


def test_a_single_format_build_says_formats_were_not_compared(build):
    def parquet_only(ix):  # as a build of formats = ["parquet"] is: no tars, so no wids shard lists
        ix.update(shards=[s for s in ix["shards"] if s["format"] == "parquet"])
        for name in ix["files"].pop("shard_lists").values():
            (build / name).unlink()
        ix["files"]["shard_lists"] = {}

    edit_index(build, parquet_only)
    shutil.rmtree(build / "wds")
    report = validate(build)
    assert report.ok, dict(report.errors)
    assert report.not_run == {"formats": "only parquet shards to compare"}


def test_read_samples_verifies_size_sha256_and_count(build):
    index = read_index(build)
    entry = index.shards[0]
    assert len(read_samples(build, entry)) == entry.samples
    path = build / entry.file
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptShard, match=f"^{entry.file}: sha256 differs from index.json"):
        read_samples(build, entry)
    path.write_bytes(bytes(data[:-10]))
    with pytest.raises(CorruptShard, match=f"^{entry.file}: {len(data) - 10} bytes, index.json says {len(data)}$"):
        read_samples(build, entry)


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
@pytest.mark.parametrize("bad, reason", [
    (b"\xff\xd8\xff\xe0 garbled", "image does not decode"),
    (cv2.imencode(".png", np.zeros((100, 100, 3), np.uint8))[1].tobytes(), "image is 100x100, the record says 64x64"),
])
def test_read_samples_decodes_every_image_at_its_recorded_size(tmp_path, fmt, bad, reason):
    from dataclasses import replace

    from mpi_data.shards.writer import parquet_name, wds_name, write_parquet_shard, write_wds_shard
    from tests.autolabel.dataset import make_sample
    from tests.shards.helpers import index_of

    samples = [make_sample(i, "train") for i in range(3)]
    samples[1] = replace(samples[1], images={**samples[1].images, "final": bad})
    if fmt == "parquet":
        info = write_parquet_shard(tmp_path, parquet_name("train", 0, 1), "train", samples)
    else:
        info = write_wds_shard(tmp_path, wds_name("train", 0), "train", samples)
    (tmp_path / "index.json").write_text(json.dumps(index_of([info])))
    with pytest.raises(CorruptShard) as e:
        read_samples(tmp_path, read_index(tmp_path).shards[0])
    assert str(e.value) == f"{info.file}: sample v2_s001 final: {reason}"
