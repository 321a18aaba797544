"""Where independent tasks run: `run_tasks(fn, jobs, on_result, ...)`, one signature for a local process pool and
for Ray, knowing nothing of what the tasks do.

`fn(job)` runs in a worker (a pool process, a Ray task on some node) and returns a picklable result;
`on_result(job, result)` runs in the calling process as each result arrives, in completion order, so whatever the
caller keeps (files it writes, totals, progress) is written by one process. A run stops at its first error, with
nothing left running: Ctrl-C, an error in `on_result`, or a failed task stops every worker at once (the pool's
processes are killed, Ray's outstanding tasks are cancelled).

Errors, the same on both engines: an exception raised by `fn` becomes `TaskFailed`, whose message names the job
(`<what> of <name(job)> failed: <the exception's repr>`), chained to the exception itself. On the local engine an
`OSError` of `fn` is raised as itself instead (a failed write: the caller names the path it could not write). A pool
process that dies is `TaskFailed` too, saying how (`_death`: killed by a signal, or a script without a main guard);
a Ray worker that dies is rerun by Ray (`ray_engine.TASK_RETRIES`), and past that is `TaskFailed` naming the job,
`... failed on the cluster: <Ray's first line>`. Ray itself (`ray_engine.RayUnavailable`: not installed, a cluster
that refuses this client) is raised as is.

No worker outlives the run: a stopped run returns only once every pool process is gone, and a pool process dies
with the process that started the run, even when that one is killed outright (SIGKILL leaves it no time to stop
anything): each worker watches the caller and ends with it (`_exit_with`), and the fork server then ends with its
last worker.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Literal, TypeVar

from mpi_data.errors import UserError

J = TypeVar("J")
R = TypeVar("R")

_IN_POOL_WORKER = False  # set in the pool's processes by `_worker_init`


class TaskFailed(UserError):
    """A task's function failed (or its worker died past what the engine retries); the message names the job."""


def in_pool_worker() -> bool:
    """Whether this process is a worker of the local pool, one of several sharing the cores (a task then uses one
    thread), rather than the calling process running the tasks one after another itself."""
    return _IN_POOL_WORKER


def run_tasks(
    fn: Callable[[J], R],
    jobs: Iterable[J],
    on_result: Callable[[J, R], None],
    *,
    engine: Literal["local", "ray"] = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    what: str = "task",
    name: Callable[[J], str] = str,
    preload: Sequence[str] | None = None,
) -> None:
    """`fn(job)` for every job on `engine`, `on_result(job, result)` here as each result arrives; no jobs, nothing
    starts.

    ``engine="local"``: ``workers`` processes (None = one per core) forked from a fork server that has imported
    ``preload`` (default: the module of ``fn``), so a worker starts with the heavy modules loaded; with one worker
    or one job, ``fn`` runs in this process, without a pool. ``fn`` must be a module-level function and jobs and
    results picklable. ``engine="ray"``: one Ray task per job on the cluster at ``ray_address`` (None = a local Ray
    for the run), ``workers`` the most in flight (None = twice the cluster's CPUs); see `ray_engine.run_tasks`.
    ``what`` and ``name(job)`` make the message of `TaskFailed` (see the module docstring for the errors)."""
    jobs = list(jobs)
    if not jobs:
        return

    def failed(job: J, cause: BaseException | str) -> TaskFailed:
        if isinstance(cause, BaseException):
            return TaskFailed(f"{what} of {name(job)} failed: {cause!r}")
        return TaskFailed(f"{what} of {name(job)} failed on the cluster: {cause}")

    if engine == "ray":
        from mpi_data import ray_engine

        ray_engine.run_tasks(fn, jobs, on_result, address=ray_address, in_flight=workers, failed=failed)
        return
    if engine != "local":
        raise ValueError(f"engine {engine!r}: one of 'local', 'ray'")
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            on_result(job, _outcome(lambda job=job: fn(job), job, failed))
    else:
        _run_pool(fn, jobs, on_result, workers, failed, what, [fn.__module__] if preload is None else list(preload))


# ---- the local engine ----------------------------------------------------------------------------------------------

def _run_pool(fn: Callable[[J], R], jobs: list[J], on_result: Callable[[J, R], None], workers: int,
              failed: Callable[[J, BaseException], TaskFailed], what: str, preload: list[str]) -> None:
    ctx = get_context("forkserver")  # workers fork from a clean server with the modules already imported
    ctx.set_forkserver_preload(preload)
    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init,
                               initargs=(dict(os.environ), os.getpid()))
    try:
        with _deferred_sigint():  # workers start during the submits: stop only once all are known
            futures = {pool.submit(fn, job): job for job in jobs}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                result = _outcome(fut.result, job, failed)
            except BrokenProcessPool as e:  # which job's process died is not known: every job in flight reports it
                raise TaskFailed(f"{what} failed: {_death(pool)}") from e
            on_result(job, result)
        pool.shutdown()
    except BaseException:
        _stop(pool)  # an error or Ctrl-C: no worker goes on running
        raise


def _death(pool: ProcessPoolExecutor) -> str:
    """Why a pool process died, from the exit codes of the pool's processes (the executor's `_processes` and its
    manager thread, read defensively: CPython details). A signal is a kill (the kernel's out-of-memory killer sends
    SIGKILL); a status of its own is an error raised before the task could start, which in practice is a script
    that starts the run outside `if __name__ == "__main__":`, so every worker, importing the script again, starts a
    pool of its own.

    The futures fail before the executor's manager thread has ended and joined the other processes; a status read
    while it reads them too can come back as 255 ("unknown"), so it is waited for first. 255 names no cause."""
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None and manager is not threading.current_thread():
        manager.join(timeout=10)
    codes = [p.exitcode for p in (getattr(pool, "_processes", None) or {}).values()]
    died = [c for c in codes if c not in (None, 0, 255, -signal.SIGTERM)]  # SIGTERM: the pool stopping the others
    if any(c < 0 for c in died):
        return f"a worker process was killed by {signal.Signals(-next(c for c in died if c < 0)).name} (killed, or out of memory)"
    if died:
        return (f"a worker process exited with status {max(died)} before its task ran (its error is printed above); "
                "a script that starts this run must do so under `if __name__ == \"__main__\":`, since every worker "
                "process imports the script again")
    return "a worker process died (killed, or out of memory)"


def _outcome(get: Callable[[], R], job: J, failed: Callable[[J, BaseException], TaskFailed]) -> R:
    """`get()`, the result of `job`: an `OSError` as itself (a failed write: the caller names the path), a broken
    pool as itself (the caller says so), any other exception as the `TaskFailed` of `failed`."""
    try:
        return get()
    except (OSError, BrokenProcessPool):
        raise
    except Exception as e:
        raise failed(job, e) from e


@contextlib.contextmanager
def _deferred_sigint() -> Iterator[None]:
    """Hold a Ctrl-C that comes during the block and raise it after (main thread only: signals are handled there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


STOP_GRACE_S = 2.0
"""How long a stopped worker has to end on SIGTERM before it gets SIGKILL."""


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (what they were writing should be a temporary file):
    SIGTERM, then SIGKILL for any still there after `STOP_GRACE_S` (one in uninterruptible disk sleep under load).
    Returns when every worker has ended."""
    procs = list((pool._processes or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for proc in procs:
        proc.join(timeout=max(0.0, deadline - time.monotonic()))
    for proc in procs:
        if proc.exitcode is None:
            proc.kill()
            proc.join()


def _worker_init(environ: dict[str, str], caller: int) -> None:
    """A worker forks from the fork server, which keeps the environment of the moment it started: take the
    parent's of now (object-store credentials and endpoints set since then, for instance). End with `caller`, the
    process running the pool (`_exit_with`)."""
    global _IN_POOL_WORKER
    _IN_POOL_WORKER = True
    os.environ.clear()
    os.environ.update(environ)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the pool
    _exit_with(caller)


EXIT_POLL_S = 0.5
"""Where a process cannot be waited on through a pidfd: how often a worker looks whether its caller is there."""


def _exit_with(caller: int) -> None:
    """End this process as soon as process `caller` has ended, however it ended (SIGKILL included), at once if it
    already has. A daemon thread waits on a pidfd of `caller` (Linux 5.3 and newer; elsewhere it polls every
    `EXIT_POLL_S`). The fork server cannot do this for its workers: each worker holds the pipe whose end tells the
    fork server its clients are gone, so the fork server outlives the caller as long as any worker does."""
    try:
        fd = os.pidfd_open(caller)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd here
        fd = None

    def wait() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while _alive(caller):
                time.sleep(EXIT_POLL_S)
        os._exit(1)

    threading.Thread(target=wait, name=f"exit-with-{caller}", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by another user
        return True
    return True
