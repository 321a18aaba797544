"""A file that is not one of our checkpoints is a one-line `CheckpointError` for every reader: probe, train --resume
and load_encoder; torch's unpickler never runs code from it and its traceback never reaches the user."""

from __future__ import annotations

import pickle
import zipfile

import pytest
import torch

from mpi_data.model import load_encoder
from mpi_data.model.checkpoint import CheckpointError, load_checkpoint
from mpi_data.train.loop import train
from mpi_data.train.probe import ProbeConfig, probe


class Payload:
    def __reduce__(self):
        return (print, ("code ran from a checkpoint",))


def _write(path, kind: str):
    if kind == "text":
        path.write_text("not a checkpoint\n")
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "random bytes":
        path.write_bytes(bytes(range(256)) * 8)
    elif kind == "zip of something else":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("notes.txt", "hello")
    elif kind == "pickle with code":
        path.write_bytes(pickle.dumps(Payload()))
    elif kind == "torch file of a list":
        torch.save([1, 2, 3], path)
    elif kind == "truncated torch file":
        torch.save({"model": {"w": torch.zeros(1000)}, "model_config": {}}, path)
        path.write_bytes(path.read_bytes()[:300])
    return path


KINDS = ["text", "empty", "random bytes", "zip of something else", "pickle with code", "torch file of a list",
         "truncated torch file"]


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("kind", KINDS)
def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path, kind, capsys):
    path = _write(tmp_path / "last.pt", kind)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    message = str(e.value)
    assert message.startswith(str(path)) and "\n" not in message and len(message) < 400
    assert "code ran" not in capsys.readouterr().out


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nothing.pt")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path)


def test_a_torch_dict_without_our_entries_is_refused_by_each_reader(tmp_path, toy_build, tiny_train):
    path = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    assert list(load_checkpoint(path)) == ["state_dict"]  # loadable, but not ours
    with pytest.raises(ValueError, match="is not an MPI checkpoint"):
        load_encoder(path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match="is not a training checkpoint"):
        train(tiny_train(), toy_build, run, resume=True)


def test_probe_resume_and_load_encoder_on_a_garbage_file(tmp_path, toy_build, tiny_train):
    garbage = _write(tmp_path / "last.pt", "random bytes")
    for call in (lambda: load_encoder(garbage), lambda: probe(garbage, toy_build, ProbeConfig(device="cpu"))):
        with pytest.raises(CheckpointError, match="is not a checkpoint torch can load safely"):
            call()
    run = tmp_path / "run"
    run.mkdir()
    _write(run / "last.pt", "text")
    with pytest.raises(CheckpointError, match="last.pt is not a checkpoint"):
        train(tiny_train(), toy_build, run, resume=True)
