"""`--engine ray`: the frame stage of `ingest` and the label phase of `autolabel` on a Ray cluster.

Ray is imported here only, and only when a run asks for it, so everything else works without it installed.

Frames: each video is one Ray task (one CPU, one decoder thread, spread over the nodes) that runs `stage_video` into
a temporary file on its own node and returns the file's bytes and its worker's peak RSS; the driver commits the
bytes to `OUT/.work/frames/<key>.parquet` exactly as the process pool's workers do. Workers therefore need ROOT
(every node reads its videos) but not OUT, which only the driver writes. A task whose worker dies (killed, out of
memory, its node lost) is run again by Ray; an error in the task itself is not retried and stops the run, naming the
video. On any error or Ctrl-C the outstanding tasks are cancelled, and a rerun skips the videos already committed.

Labels: Ray Data over the shard groups of the parent: each group is read where it is scheduled (SRC must be
readable from every node), its targets are captioned by a pool of captioner actors (`map_batches`, one model per GPU
for a local model, or CPU actors; each server-backend actor keeps `concurrency` requests in flight), and the driver
stores every answer in the answer cache as it arrives, so caching and resume are those of the local engine.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

RAY_MISSING = "--engine ray needs Ray: pip install 'mpi-data[ray]'"
TASK_RETRIES = 3  # runs of a frame task after its worker died, before the build stops
TOKEN_HOWTO = ("the head node's token (`ray get-auth-token` there) in ~/.ray/auth_token, in a file RAY_AUTH_TOKEN_PATH "
               "names, or in RAY_AUTH_TOKEN")


class RayUnavailable(RuntimeError):
    """Ray cannot run this command: it is not importable, or the cluster refused this client. The message is the
    one line to print."""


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

def stage_video_task(args: tuple) -> tuple[bytes, int]:
    """Ray task: `stage_video` of one video into a temporary file on this node; its bytes and the peak RSS."""
    from mpi_data.ingest import stage_video

    with tempfile.TemporaryDirectory(prefix="mpi-data-stage-") as tmp:
        dest = Path(tmp) / "staged.parquet"
        rss = stage_video(*args, str(dest), 1)
        return dest.read_bytes(), rss


def stage_videos(jobs: list[tuple[tuple, Path]], address: str | None, in_flight: int | None,
                 commit_bytes: Callable[[Path, bytes], None], on_done: Callable[[], None]) -> int:
    """Run `stage_video_task` for every (args, destination) job on Ray and commit each result as it arrives.

    At most `in_flight` tasks are submitted at once (default: twice the cluster's CPUs), so results never pile up in
    the object store. Returns the largest peak RSS a task reported, in bytes."""
    from mpi_data.ingest import IngestError

    try:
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
                        args, dest = queue.pop()
                        pending[remote.remote(args)] = (args[1], dest)
                    [ready], _ = ray.wait(list(pending), num_returns=1)
                    video, dest = pending.pop(ready)
                    try:
                        data, rss = ray.get(ready)
                    except RayTaskError as e:
                        raise IngestError(f"frame extraction of {video} failed: {e.cause!r}; rerun to resume the "
                                          "build") from None
                    except RayError as e:  # its worker died more often than Ray retries, or its node was lost
                        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                        raise IngestError(f"frame extraction of {video} failed on the cluster: {first}; rerun to "
                                          "resume the build") from None
                    commit_bytes(dest, data)
                    peak = max(peak, rss)
                    on_done()
            except BaseException:
                for ref in pending:  # an error or Ctrl-C: nothing goes on running for this build
                    ray.cancel(ref, force=True)
                raise
            return peak
    except RayUnavailable as e:  # the cluster refused this client
        raise IngestError(str(e)) from None


# ---- autolabel: captioner actors over Ray Data ---------------------------------------------------------------------

ANSWER_FIELDS = ("sample_id", "text", "error", "detail", "attempts")


class CaptionActor:
    """One captioner (a local model, or a server client with `concurrency` requests in flight) per Ray actor."""

    def __init__(self, cfg_json: str):
        from mpi_data.autolabel.backend import make_captioner
        from mpi_data.autolabel.config import AutolabelConfig

        self.captioner = make_captioner(AutolabelConfig.model_validate_json(cfg_json))

    def __call__(self, batch: dict) -> dict:
        from mpi_data.autolabel.backend import CaptionRequest

        requests = [CaptionRequest(str(sid), str(prompt), bytes(init), bytes(final)) for sid, prompt, init, final
                    in zip(batch["sample_id"], batch["prompt"], batch["init"], batch["final"], strict=True)]
        out: dict[str, list] = {k: [] for k in ANSWER_FIELDS}
        for req, ans in self.captioner.stream(requests):
            out["sample_id"].append(req.sample_id)
            out["text"].append(ans.text)
            out["error"].append(None if ans.error is None else str(ans.error))
            out["detail"].append(ans.detail)
            out["attempts"].append(ans.attempts)
        return out


_PROMPTS: dict[str, dict[str, str]] = {}  # per worker process: the run's prompts, fetched once, by object id


def _read_targets(src: str, prompts_ref) -> Callable[[dict], list[dict]]:
    """Ray Data `flat_map`: one shard group of the parent -> a row per caption target it holds, with its images."""

    def read(item: dict) -> list[dict]:
        import ray

        from mpi_data.shards.index import ShardEntry, read_samples

        key = prompts_ref.hex()
        if key not in _PROMPTS:
            _PROMPTS[key] = ray.get(prompts_ref)
        prompts = _PROMPTS[key]
        entry = ShardEntry.model_validate_json(item["entry"])
        return [{"sample_id": rec.sample_id, "prompt": prompts[rec.sample_id], "init": images["init"],
                 "final": images["final"]}
                for rec, images in read_samples(Path(src), entry) if rec.sample_id in prompts]

    return read


def caption_on_ray(cfg, src: Path, entries: list, prompts: dict[str, str]) -> Iterator[tuple[str, object]]:
    """(sample_id, Answer) for every sample of `prompts` found in the shards `entries`, as the actors answer."""
    from mpi_data.autolabel.backend import Answer
    from mpi_data.autolabel.captions import Failure
    from mpi_data.shards.index import CorruptShard

    # the command's own bar shows the progress and an error is raised here as one line, so Ray Data's log (which
    # prints a task's traceback) stays quiet unless the user sets its level
    os.environ.setdefault("RAY_DATA_LOG_LEVEL", "CRITICAL")
    with connected(cfg.ray_address) as ray:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        ctx.print_on_execution_start = False
        ctx.raise_original_map_exception = True  # a bad shard surfaces as our CorruptShard, not Ray's wrapper
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0)) if cfg.backend == "transformers" and cfg.device != "cpu" else 0
        actors = cfg.ray_actors or gpus or max(1, int(resources.get("CPU", 1)))
        remote_args = {"num_gpus": 1} if gpus else {"num_cpus": 1}
        key = os.environ.get(cfg.api_key_env) if cfg.backend == "openai" else None
        if key:  # the server's key, from this process's environment, for the actors wherever they run
            remote_args["runtime_env"] = {"env_vars": {cfg.api_key_env: key}}
        prompts_ref = ray.put(prompts)
        items = [{"entry": e.model_dump_json()} for e in entries]
        ds = (ray.data.from_items(items, override_num_blocks=max(1, len(items)))
              # reading a shard is light: it takes no CPU slot, so the actors can hold all of them
              .flat_map(_read_targets(str(src), prompts_ref), num_cpus=0)
              .map_batches(CaptionActor, fn_constructor_args=(cfg.model_dump_json(),), batch_size=cfg.batch_size,
                           compute=ray.data.ActorPoolStrategy(size=actors), **remote_args))
        try:
            for row in ds.iter_rows():
                error = row["error"]
                yield str(row["sample_id"]), Answer(text=row["text"], error=None if error is None else Failure(error),
                                                    detail=str(row["detail"]), attempts=int(row["attempts"]))
        except CorruptShard as e:  # raised as Ray's RayTaskError(CorruptShard): its own text is a traceback
            raise CorruptShard(f"{src}: {getattr(e, 'cause', e)}; run `mpi-data validate {src}`") from None
