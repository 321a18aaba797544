"""Progress as a person reads it: plain lines every few seconds when the output is a file, numbers to 3-4 digits."""

from __future__ import annotations

import time

import pytest

from mpi_data.report import terminal
from mpi_data.report.terminal import Bars, format_metrics, format_number


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def plain(capsys):
    """A clock the test moves; Bars write to the captured stderr, which is not a terminal."""
    assert not terminal.console.is_terminal
    return Clock()


def lines(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line.strip()]


def test_numbers_keep_three_to_four_significant_digits():
    assert format_number(1.25e-5, 3) == "1.25e-05" and format_number(0.000123456) == "0.0001235"
    assert format_number(812.3456) == "812.3" and format_number(40) == "40"
    text = format_metrics({"step": 3, "epoch": 0.5, "lr": 0.0031249, "samples_per_s": 41.234, "val_loss": 4.5678,
                           "loss_pred": 1.23456, "loss": 4.97312})
    assert text == "loss 4.973 loss_pred 1.235 val_loss 4.568 lr 0.00312 samples/s 41.23"


def test_a_line_at_the_start_every_interval_and_at_the_end(plain, capsys):
    with Bars(every=10, clock=plain) as bars:
        for step in range(1, 31):  # one step a second
            bars.update("train", step, 30, {"lr": 1e-3, **({"loss": 2.0 / step} if step % 5 == 0 else {})})
            plain.now += 1
    got = lines(capsys)
    assert [line.split()[1] for line in got] == ["1/30", "11/30", "21/30", "30/30"]
    assert got[0] == "training 1/30 (3%) lr 0.001 elapsed 0:00:00"
    assert got[1] == "training 11/30 (37%) loss 0.2 lr 0.001 elapsed 0:00:10 ETA 0:00:19"  # the latest loss kept
    assert got[-1].startswith("training 30/30 (100%) loss 0.06667 lr 0.001 elapsed 0:00:29") and "ETA" not in got[-1]


def test_interval_zero_prints_every_update_and_phases_keep_their_own_lines(plain, capsys):
    with Bars(every=0, clock=plain) as bars:
        for done in range(1, 4):
            bars.update("videos", done, 3)
            bars.update("shards", done - 1, 2)
            plain.now += 2
    got = lines(capsys)
    assert [line for line in got if line.startswith("encoding videos")] == [
        "encoding videos 1/3 (33%) elapsed 0:00:00", "encoding videos 2/3 (67%) elapsed 0:00:02 ETA 0:00:02",
        "encoding videos 3/3 (100%) elapsed 0:00:04"]
    assert [line.split()[2] for line in got if line.startswith("writing shards")] == ["0/2", "1/2", "2/2"]


def test_an_unfinished_phase_prints_where_it_stopped(plain, capsys):
    with pytest.raises(KeyboardInterrupt):
        with Bars(every=60, clock=plain) as bars:
            bars.update("frames", 1, 9)
            plain.now += 5
            bars.update("frames", 4, 9)
            raise KeyboardInterrupt
    assert lines(capsys) == ["decoding videos 1/9 (11%) elapsed 0:00:00",
                             "decoding videos 4/9 (44%) elapsed 0:00:05 ETA 0:00:08"]


def test_the_global_interval_is_the_default(monkeypatch):
    monkeypatch.setattr(terminal, "PROGRESS_EVERY", 2.5)
    assert Bars().every == 2.5 and Bars(every=0).every == 0


def test_on_a_terminal_the_train_bar_shows_the_loss_and_throughput(monkeypatch):
    import io

    from rich.console import Console

    screen = io.StringIO()
    monkeypatch.setattr(terminal, "console", Console(file=screen, force_terminal=True, width=160))
    with Bars() as bars:
        assert not bars.plain
        bars.update("train", 1, 4, {"step": 1, "lr": 1e-3})
        bars.update("train", 2, 4, {"step": 2, "lr": 2e-3, "loss": 1.2345, "samples_per_s": 812.34})
        bars.update("train", 3, 4, {"step": 3, "lr": 3e-3})  # the loss of step 2 stays until the next one
    final = screen.getvalue().rsplit("training", 1)[-1]
    assert "3/4" in final and "loss 1.234" in final and "samples/s 812.3" in final and "lr 0.003" in final


def test_a_phase_waiting_for_its_next_update_repeats_its_line(capsys):
    """An evaluation job may take minutes between updates: the line comes again every interval meanwhile."""
    with Bars(every=0.2) as bars:
        bars.update("policies", 1, 4)
        time.sleep(0.9)
        bars.update("policies", 4, 4)
        time.sleep(0.5)  # a finished phase is not repeated
    got = lines(capsys)
    assert got[0] == "policies 1/4 (25%) elapsed 0:00:00" and got[-1].startswith("policies 4/4 (100%)")
    assert len([line for line in got if line.startswith("policies 1/4")]) >= 3
    assert len([line for line in got if line.startswith("policies 4/4")]) == 1
