"""The ablation grid: a table row per run plus the baseline, skipped runs on rerun, refusals."""

from __future__ import annotations

import json

import pytest

import mpi_data.train.ablate as ablate_module
from mpi_data.train.ablate import ablate, final_losses, load_grid


@pytest.fixture
def grid(tmp_path, tiny_text_encoder):
    base = tmp_path / "base.toml"
    base.write_text(f"""preset = "tiny"
base_lr = 0.05
min_lr = 1e-5
warmup_epochs = 1
effective_batch = 8
max_steps = 2
num_workers = 0
log_every = 1
device = "cpu"
[model]
image_size = 32
patch_size = 8
text_encoder = "{tiny_text_encoder}"
[loader]
batch_size = 4
""")
    path = tmp_path / "grid.toml"
    path.write_text("""base = "base.toml"
[overrides]
max_steps = 3
[probe]
ridge = 0.1
device = "cpu"
[[runs]]
name = "mpi"
[[runs]]
name = "p0"
p = 0.0
[[runs]]
name = "decoder-none"
decoder = "none"
language = "off"
[[runs]]
name = "sequential"
frames = "sequential"
p = 0.0
""")
    return path


def test_grid_trains_probes_and_tabulates_every_run(grid, toy_build, tmp_path, monkeypatch):
    root = tmp_path / "runs"
    table = ablate(toy_build, grid, root)
    text = table.read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| run")]
    assert [r.split(" | ")[0][2:] for r in rows] == ["mpi", "p0", "decoder-none", "sequential", "mean box"]
    mpi, p0, none, sequential, baseline = (r.split(" | ") for r in rows)
    assert mpi[1] == "(full MPI)" and p0[1] == "p=0.0" and none[1] == "decoder=none, language=off"
    assert none[5] == "–" and none[6] == "–" and none[4] != "–"  # no L_det, no L_con; L_pred logged
    assert "skipped" in sequential[-1] and "--sequential-shards" in sequential[-1]
    assert all(float(x) >= 0 for x in baseline[-2:-1])
    assert "AP@0.5 is the share" in text and "scored on val, n = 16" in text
    done = json.loads((root / "mpi" / "done.json").read_text())
    assert done["step"] == 3 and set(done["final"]) == {"loss", "loss_pred", "loss_det", "loss_con"}
    assert done["probe"]["ridge"] == 0.1 and done["probe"]["n_val"] == 16
    assert not (root / "sequential").exists()

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(ablate_module, "train", no_training)
    assert ablate(toy_build, grid, root).read_text() == text
    # runs recorded before `precision` existed trained in fp32, as this grid does: they still count
    for done_file in root.glob("*/done.json"):
        recorded = json.loads(done_file.read_text())
        del recorded["config"]["precision"]
        done_file.write_text(json.dumps(recorded))
    assert ablate(toy_build, grid, root).read_text() == text


def test_a_cut_short_run_resumes_and_a_changed_run_is_refused(grid, toy_build, tmp_path, monkeypatch):
    root = tmp_path / "runs"
    ablate(toy_build, grid, root)
    (root / "p0" / "done.json").unlink()
    calls = []
    real_train = ablate_module.train
    monkeypatch.setattr(ablate_module, "train", lambda *a, **k: calls.append(k["resume"]) or real_train(*a, **k))
    ablate(toy_build, grid, root)
    assert calls == [True] and (root / "p0" / "done.json").exists()

    grid.write_text(grid.read_text().replace("max_steps = 3", "max_steps = 4"))
    with pytest.raises(ValueError, match="delete that run folder"):
        ablate(toy_build, grid, root)


def test_grid_errors_name_the_problem(tmp_path):
    bad = tmp_path / "g.toml"
    bad.write_text('[[runs]]\nname = "a"\nmasking = 0.75\n')
    with pytest.raises(ValueError, match="unknown ablation flag"):
        load_grid(bad)
    bad.write_text('[[runs]]\nname = "a"\n[[runs]]\nname = "a"\np = 0.0\n')
    with pytest.raises(ValueError, match="more than once"):
        load_grid(bad)
    bad.write_text('[[runs]]\nname = "a/b"\n')
    with pytest.raises(ValueError, match="names a folder"):
        load_grid(bad)


def test_final_losses_average_the_last_quarter():
    records = [{"step": i, "loss": float(i), "loss_pred": 1.0} for i in range(1, 9)]
    assert final_losses(records) == {"loss": 7.5, "loss_pred": 1.0}
    assert final_losses([]) == {}


def test_a_run_can_repeat_under_another_seed(grid, toy_build, tmp_path):
    grid.write_text(grid.read_text().split("[[runs]]")[0] + '[[runs]]\nname = "mpi"\n[[runs]]\nname = "mpi-s7"\n'
                    'seed = 7\n')
    spec = load_grid(grid)
    assert [(r.name, r.seed, r.flags) for r in spec.runs] == [("mpi", None, {}), ("mpi-s7", 7, {})]
    root = tmp_path / "runs"
    text = ablate(toy_build, grid, root).read_text()
    done = {n: json.loads((root / n / "done.json").read_text()) for n in ("mpi", "mpi-s7")}
    assert done["mpi"]["config"]["seed"] == 21 and done["mpi-s7"]["config"]["seed"] == 7
    assert done["mpi-s7"]["config"]["loader"]["seed"] == 7                       # data order follows the seed
    assert done["mpi"]["final"] != done["mpi-s7"]["final"]
    assert "| mpi-s7 | seed=7 |" in text
