"""The command line end to end on the synthetic root: exit codes, outputs, messages."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from cli import app
from tests.conftest import VAL_FRACTION

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_vlm_folder(tmp_path_factory):
    from tests.autolabel.tiny_models import build_tiny_llava

    return build_tiny_llava(tmp_path_factory.mktemp("models") / "tiny-llava")


def test_help_lists_every_stage():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("synth", "ingest", "validate", "inspect", "autolabel", "schema"):
        assert cmd in res.output


def test_manifest_only_prints_the_accounting(synth, tmp_path):
    res = runner.invoke(app, ["ingest", str(synth.root), str(tmp_path / "m"), "--manifest-only"])
    assert res.exit_code == 0, res.output
    truth = synth.truth["annotation_files"]["v2/annotations/fho_main.json"]
    n = len(truth["accepted"]) + len(truth["rejected"])
    assert f"actions read {n} = accepted {len(truth['accepted'])} + rejected {len(truth['rejected'])}: ok" in \
        " ".join(res.output.split())
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["index.json", "manifest.parquet", "rejects.parquet"]


def test_validate_and_inspect_on_a_build(builds, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(builds("clips"), out)
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["inspect", str(out), "--n", "4", "--out", str(tmp_path / "sheet.png")])
    assert res.exit_code == 0 and (tmp_path / "sheet.png").stat().st_size > 1000
    (out / "manifest.parquet").write_bytes(b"broken")
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 1 and "manifest" in res.output


def test_bad_input_is_a_clear_error(tmp_path):
    (tmp_path / "v2/annotations").mkdir(parents=True)
    (tmp_path / "v2/annotations/fho_main.json").write_text('{"videos": [{"video_uid": 3')
    res = runner.invoke(app, ["ingest", str(tmp_path), str(tmp_path / "out"), "--manifest-only"])
    assert res.exit_code == 1 and "fho_main.json" in res.output and "not valid JSON" in " ".join(res.output.split())
    assert not (tmp_path / "out").exists()
    res = runner.invoke(app, ["ingest", str(tmp_path / "nowhere"), str(tmp_path / "out2")])
    assert res.exit_code == 1 and "does not exist" in " ".join(res.output.split())
    res = runner.invoke(app, ["ingest", str(tmp_path / "v2"), str(tmp_path / "out2")])
    assert res.exit_code == 1 and "no FHO annotations" in " ".join(res.output.split())


def test_rerun_says_nothing_to_do(synth, tmp_path):
    args = ["ingest", str(synth.root), str(tmp_path / "m"), "--manifest-only", "--val-fraction", str(VAL_FRACTION)]
    assert runner.invoke(app, args).exit_code == 0
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "nothing to do" in res.output
    res = runner.invoke(app, [*args[:-1], "0.9"])
    assert res.exit_code == 1 and "--overwrite" in res.output


def test_autolabel_a_real_build_then_validate(builds, tmp_path, tiny_vlm_folder):
    out = tmp_path / "labelled"
    res = runner.invoke(app, ["autolabel", str(builds("clips")), str(out), "--model", str(tiny_vlm_folder),
                              "--mode", "add", "--batch-size", "4"])
    assert res.exit_code == 0, res.output
    index = json.loads((out / "index.json").read_text())
    assert index["lineage"]["parent"].endswith(builds("clips").name)
    assert runner.invoke(app, ["validate", str(out)]).exit_code == 0
