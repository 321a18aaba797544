"""`--engine ray`: connecting to Ray (a local one, or a cluster with its authentication), and the frame stage of
`ingest` as Ray tasks. `autolabel.on_ray` runs the label phase of `autolabel` over the same connection.

Ray is imported here (and in `autolabel.on_ray`) only, and only when a run asks for it, so everything else works
without it installed.

Frames: each video is one Ray task (one CPU, one decoder thread, spread over the nodes) that runs `stage_video` into
a temporary file on its own node and returns the file's bytes and its worker's peak RSS; the driver commits the
bytes to `OUT/.work/frames/<key>.parquet` exactly as the process pool's workers do. Workers therefore need ROOT
(every node reads its videos) but not OUT, which only the driver writes. A task whose worker dies (killed, out of
memory, its node lost) is run again by Ray; an error in the task itself is not retried and stops the run, naming the
video. On any error or Ctrl-C the outstanding tasks are cancelled, and a rerun skips the videos already committed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mpi_data.frames.stage import VideoJob

RAY_MISSING = "--engine ray needs Ray: pip install 'mpi-data[ray]'"
TASK_RETRIES = 3  # runs of a frame task after its worker died, before the build stops
TOKEN_HOWTO = ("the head node's token (`ray get-auth-token` there) in ~/.ray/auth_token, in a file RAY_AUTH_TOKEN_PATH "
               "names, or in RAY_AUTH_TOKEN")


class RayUnavailable(RuntimeError):
    """Ray cannot run this command: it is not importable, or the cluster refused this client. The message is the
    one line to print."""


class RayTaskFailed(RuntimeError):
    """A task failed by itself, or its worker died more often than Ray retries; the message names the work."""


def import_ray():
    try:
        import ray
    except ImportError:
        raise RayUnavailable(RAY_MISSING) from None
    return ray


def _has_token() -> bool:
    """Whether Ray finds a token for this process where it looks (the token itself is never read into our code)."""
    if os.environ.get("RAY_AUTH_TOKEN", "").strip():
        return True
    named = os.environ.get("RAY_AUTH_TOKEN_PATH")
    path = Path(named).expanduser() if named else Path.home() / ".ray" / "auth_token"
    return path.is_file() and path.stat().st_size > 0


def refusal(address: str | None, ray_message: str) -> str:
    """One line for a Ray `AuthenticationError`: which side of token authentication disagrees, and the fix.

    Ray (2.61 and later) turns token authentication on unless RAY_AUTH_MODE=disabled is set, on a cluster and on a
    client alike, and takes the token from RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token. Its message
    names every possible fix at once; this one names the fix for the case at hand, found from this process's
    settings. The token is Ray's business: nothing here reads, stores or prints it."""
    where = f"the Ray cluster at {address}" if address else "the local Ray"
    if os.environ.get("RAY_AUTH_MODE", "").strip().lower() == "disabled":
        fix = (f"it uses token authentication and RAY_AUTH_MODE=disabled is set here: unset it and give this "
               f"machine {TOKEN_HOWTO}")
    elif "InvalidAuthToken" in ray_message or "incorrect" in ray_message:
        fix = f"it rejected this machine's token: use {TOKEN_HOWTO}"
    elif _has_token():
        fix = ("it has token authentication disabled (started with RAY_AUTH_MODE=disabled): set RAY_AUTH_MODE=disabled "
               "here too")
    else:
        fix = (f"this machine has no Ray token: put {TOKEN_HOWTO}; if the cluster was started with "
               "RAY_AUTH_MODE=disabled, set RAY_AUTH_MODE=disabled here too")
    return f"{where} refused this client: {fix}"


@contextlib.contextmanager
def connected(address: str | None) -> Iterator:
    """Ray, connected to the cluster at `address` (host:port, `auto`), or to a local Ray started now (None) and
    stopped after. A process already connected (a notebook, a test) keeps its connection.

    Authentication is Ray's own: a local Ray makes its token (in ~/.ray/auth_token) when there is none; a cluster
    needs the token it was started with, or RAY_AUTH_MODE=disabled on both sides. A refusal raises
    `RayUnavailable` with the line of `refusal`."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    from ray.exceptions import AuthenticationError

    kwargs = {"include_dashboard": False} if address is None else {}
    try:
        ray.init(address=address or "local", logging_level=logging.WARNING, log_to_driver=False, **kwargs)
    except AuthenticationError as e:
        raise RayUnavailable(refusal(address, str(e))) from None
    try:
        yield ray
    finally:
        ray.shutdown()


# ---- ingest: one task per video ------------------------------------------------------------------------------------

def stage_video_task(job: VideoJob) -> tuple[bytes, int]:
    """Ray task: `stage_video` of one `VideoJob` into a temporary file on this node; its bytes and the peak RSS."""
    from mpi_data.frames.stage import stage_video

    with tempfile.TemporaryDirectory(prefix="mpi-data-stage-") as tmp:
        dest = Path(tmp) / "staged.parquet"
        rss = stage_video(job, dest, 1)
        return dest.read_bytes(), rss


def stage_videos(jobs: list[tuple[VideoJob, Path]], address: str | None, in_flight: int | None,
                 commit_bytes: Callable[[Path, bytes], None], on_done: Callable[[], None]) -> int:
    """Run `stage_video_task` for every (VideoJob, destination) job on Ray and commit each result as it arrives.

    At most `in_flight` tasks are submitted at once (default: twice the cluster's CPUs), so results never pile up in
    the object store. Returns the largest peak RSS a task reported, in bytes. Raises `RayUnavailable` when the
    cluster refuses this client and `RayTaskFailed` naming the video when a task fails."""
    with connected(address) as ray:
        from ray.exceptions import RayError, RayTaskError

        remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES, retry_exceptions=False,
                            scheduling_strategy="SPREAD")(stage_video_task)
        limit = in_flight or max(1, 2 * int(ray.cluster_resources().get("CPU", 1)))
        queue = list(reversed(jobs))
        pending: dict = {}
        peak = 0
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    job, dest = queue.pop()
                    pending[remote.remote(job)] = (job.video_file, dest)
                [ready], _ = ray.wait(list(pending), num_returns=1)
                video, dest = pending.pop(ready)
                try:
                    data, rss = ray.get(ready)
                except RayTaskError as e:
                    raise RayTaskFailed(f"frame extraction of {video} failed: {e.cause!r}; rerun to resume the "
                                        "build") from None
                except RayError as e:  # its worker died more often than Ray retries, or its node was lost
                    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                    raise RayTaskFailed(f"frame extraction of {video} failed on the cluster: {first}; rerun to "
                                        "resume the build") from None
                commit_bytes(dest, data)
                peak = max(peak, rss)
                on_done()
        except BaseException:
            for ref in pending:  # an error or Ctrl-C: nothing goes on running for this build
                ray.cancel(ref, force=True)
            raise
        return peak
