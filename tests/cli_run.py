"""Running an `mpi-data` command in this process, as a finished process would be seen: exit status, stdout, stderr.

For tests whose command needs no process of its own (one not killed, not limited, not on Ray, not reading settings
that a process reads once at start): the imports are paid for once per test process instead of once per command,
seconds each (torch, transformers). A crash shows in stderr as its traceback, as a process would print it.
"""

from __future__ import annotations

import subprocess
import traceback
from collections.abc import Mapping, Sequence


def cli_here(args: Sequence[str], env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess:
    """`mpi-data ARGS` through Typer's test runner, with `env` set in os.environ while it runs."""
    from typer.testing import CliRunner

    from cli import app

    res = CliRunner(env=dict(env or {})).invoke(app, list(args))
    crash = "" if res.exception is None or isinstance(res.exception, SystemExit) else "".join(
        traceback.format_exception(res.exception))
    return subprocess.CompletedProcess(["mpi-data", *args], res.exit_code, res.stdout, res.stderr + crash)
