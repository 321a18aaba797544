"""What a newcomer reads first: help on every command (`-h`), the version, defaults shown, logs not hard-wrapped."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from tests.train.conftest import tiny_train  # noqa: F401  (a fixture)

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ["synth", "ingest", "validate", "inspect", "export", "view", "autolabel", "train", "ablate", "probe", "schema",
            "eval", "eval metaworld"]


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"mpi-data {version('mpi-data')}"


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_dash_h_is_help(command):
    args = command.split() if command else []
    short, long = runner.invoke(app, [*args, "-h"]), runner.invoke(app, [*args, "--help"])
    assert short.exit_code == 0 and long.exit_code == 0
    assert short.output == long.output and "Usage:" in short.output
    assert "\\[" not in short.output  # help is plain text: no markup escapes show


def test_ingest_help_shows_every_recipe_default():
    from mpi_data.ingest.config import FramesConfig, IngestConfig, ShardConfig

    text = " ".join(runner.invoke(app, ["ingest", "-h"], terminal_width=200).output.split())
    shown = {"videos": "clips", "val_fraction": "0.1", "image_size": "224", "crop": "center", "image_format": "jpeg",
             "quality": "95", "min_visible": "0.5", "variant": "keyframes", "stride": "1", "formats": "parquet,wds",
             "shard_samples": "1000", "seed": "0"}
    for model in (IngestConfig, FramesConfig, ShardConfig):
        for name, value in shown.items():
            if name in model.model_fields:
                assert str(model.model_fields[name].default).replace("['parquet', 'wds']", "parquet,wds") == value
    for name, value in shown.items():
        flag = "--format" if name == "formats" else "--" + name.replace("_", "-")
        after = text.split(f" {flag} ", 1)[1]
        assert after.split(" --", 1)[0].endswith(f"[default: {value}]"), (flag, after[:200])
    assert "[default: one per core]" in text


@pytest.mark.parametrize("command", COMMANDS)
def test_defaults_show_as_plain_values(command):
    """Click wraps a text default in parentheses (`[default: (clips)]`); every option here shows the value."""
    text = " ".join(runner.invoke(app, [*command.split(), "-h"], terminal_width=200).output.split())
    assert "[default: (" not in text, text[text.index("[default: ("):][:80]
    if command == "train":
        for shown in ("[default: jsonl]", "[default: 1000]", "[default: none]", "[default: none: the small preset]"):
            assert shown in text, shown
        assert "the defaults of the `small` preset are used" in text


def test_progress_interval_is_a_global_option():
    text = " ".join(runner.invoke(app, ["-h"], terminal_width=200).output.split())
    assert "--progress-every SECONDS" in text and "[env var: MPI_DATA_PROGRESS_EVERY; default: 10.0; x>=0]" in text


def test_log_lines_are_not_cut_at_80_columns(tmp_path):
    out = tmp_path / ("a-folder-with-a-name-long-enough-to-pass-eighty-columns-" * 2)
    res = subprocess.run([sys.executable, "-m", "cli", "schema", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    wrote = [line for line in res.stderr.splitlines() if line.startswith("wrote ")]
    assert wrote and all(Path(line.removeprefix("wrote ")).is_file() for line in wrote)


def test_a_build_without_val_says_so(synth, tmp_path):
    res = runner.invoke(app, ["ingest", str(synth.root), str(tmp_path / "b"), "--val-fraction", "0"])
    assert res.exit_code == 0, res.output
    assert "warning: no val split" in " ".join(res.output.split())


def test_probe_says_loudly_when_it_scores_train_samples(tiny_train, tmp_path):  # noqa: F811
    from mpi_data.train.loop import train
    from tests.train.helpers import make_build

    shards = make_build(tmp_path / "b", n_train=40, n_val=0, size=32)
    train(tiny_train(max_steps=1, model={"language": False}), shards, tmp_path / "run")
    res = runner.invoke(app, ["probe", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--shards", str(shards)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "warning: this build has no val split" in text and "saw in pre-training" in text
