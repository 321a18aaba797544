"""Every shell command the README and the pages of docs/ show runs as written, or is listed here with the reason
it is not run.

The ```bash blocks of README.md and docs/*.md are read line by line (backslash continuations joined, comments dropped). Each command
must match exactly one rule below. A rule runs the command in a subprocess with its placeholders bound to small real
things (ROOT: a synthetic Ego4D root; OUT: a fresh folder for `ingest`, a finished build elsewhere; model folders:
tiny random models; a vLLM URL: a loopback server) and tiny settings appended where a command would run for long;
or it gives the reason the command cannot run here (a GPU, a 7B model, an external server, minutes of CPU).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.cli_run import cli_here

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]

TINY_CONFIG = "pipelines/mpi-tiny.toml"
# appended to commands that would otherwise train for minutes: one step, and its validation on one batch rather than
# the whole split, in float32 (the bf16 of mpi-small.toml, on a CPU without bf16 units, takes about 20 s per sample
# and direction; tests/train/test_loop.py trains under bf16 on the CPU)
TINY_TRAIN = ["--max-steps", "1", "--batch-size", "1", "--effective-batch", "4", "--num-workers", "0",
              "--device", "cpu", "--precision", "fp32", "--checkpoint-every", "1", "--val-batches", "1"]


def readme_commands(text: str) -> list[str]:
    """The shell commands of the README's bash blocks, continuations joined and comments dropped."""
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M):
        pending = ""
        for line in block.splitlines():
            line = pending + line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else pending
            if line.endswith("\\"):
                pending = line[:-1].rstrip() + " "
                continue
            pending = ""
            if line.strip():
                commands.append(" ".join(line.split()))
    return commands


@dataclass(frozen=True)
class Rule:
    pattern: str  # a regex the whole command must match
    skip: str | None = None  # why the command is not run here; None: run it


RULES = [
    Rule(r"make test", skip="the suite itself: CI runs it as .ci/run"),
    Rule(r"make demo", skip="runs for minutes; its stages are each run here and by tests/test_cli.py"),
    Rule(r"vllm serve .*", skip="an external GPU server; the client side runs against a loopback server below"),
    Rule(r"python benchmarks/\S+\.py.*", skip="benchmarks run for minutes; each times our code against its baseline"),
    Rule(r"pip install .*|apt-get install .*", skip="installs packages; `make setup` installs the same"),
    Rule(r"ray get-auth-token .*", skip="writes ~/.ray/auth_token; tests/ray_cluster.py makes the session's token "
                                        "in a file of its own and names it in RAY_AUTH_TOKEN_PATH"),
    Rule(r"ray start .*", skip="starts a cluster; tests/ray_cluster.py starts a two-node one the same way, and the "
                              "--engine ray commands below run on it"),
    Rule(r"mpi-data eval metaworld .*", skip="an hour of CPU at these sizes; tests/eval/test_cli_metaworld.py runs "
                                            "the command at 1 task x 5 demos x 5 episodes"),
    Rule(r"mpi-data (synth|ingest|validate|inspect|probe|schema) (?!.*--video-uids).*"),
    Rule(r"mpi-data ingest ROOT \S+ --video-uids .*", skip="reads the uid file the manifest-only command before it "
         "wrote; tests/ingest/test_subsets.py runs that round trip"),
    Rule(r"ego4d --output_directory .*", skip="the Ego4D CLI downloads from Ego4D's own S3 bucket, with the "
         "credentials of a signed license"),
    Rule(r"mpi-data export OUT DEST --format coco"),
    Rule(r"mpi-data export OUT --format fiftyone .*", skip="starts FiftyOne's database; tests/export/test_fiftyone.py "
         "runs this export with the database in a temporary folder and reads the dataset back"),
    Rule(r"mpi-data view OUT.*", skip="serves the App until it is stopped; tests/export/test_app.py runs it on a "
         "free port and drives it in Chromium"),
    Rule(r"mpi-data autolabel .*"),
    Rule(r"mpi-data train --shards .*"),
    Rule(r"mpi-data train \.\.\. --resume", skip="run by test_resume_command_continues_a_run, after the run it resumes"),
    Rule(r"mpi-data train \.\.\. --resume --max-steps \d+ --extend-schedule",
         skip="run by test_resume_command_continues_a_run, after the run it extends"),
    Rule(r"tensorboard --logdir .*", skip="starts a web server; tests/train/test_track.py reads the event files back "
                                         "with TensorBoard's EventAccumulator"),
    Rule(r"wandb sync .*", skip="uploads to the W&B server; tests/train/test_track.py reads back the offline run "
                                "it would upload"),
    Rule(r"mpi-data train \.\.\. .*--init-from .*",
         skip="needs a released MPI folder; tests/train/test_init_from.py starts from one in the released layout"),
    Rule(r"torchrun .* -m cli train .*"),
]


def rule_for(command: str) -> Rule:
    matches = [r for r in RULES if re.fullmatch(r.pattern, command)]
    assert len(matches) == 1, (f"README command {command!r} matches {len(matches)} rules in tests/test_readme.py: "
                               "give it exactly one (run it, or say why not)")
    return matches[0]


COMMANDS = list(dict.fromkeys(c for page in PAGES for c in readme_commands(page.read_text())))


def test_the_readme_has_commands_and_each_has_one_rule():
    assert any(c.startswith("mpi-data ingest") for c in COMMANDS) and any(c.startswith("torchrun") for c in COMMANDS)
    for command in COMMANDS:
        rule_for(command)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def places(synth, builds, s3, tmp_path_factory):
    """What the README's placeholders stand for here; `s3://bucket` is a bucket of the local S3 endpoint holding the
    synthetic root at `ego4d/` and its build at `builds/fho-v2/`."""
    from tests.autolabel.tiny_models import build_tiny_llava
    from tests.s3 import upload_folder

    models = tmp_path_factory.mktemp("readme_models")
    bucket = s3.bucket()
    upload_folder(synth.root, f"{bucket}/ego4d")
    upload_folder(builds("clips"), f"{bucket}/builds/fho-v2")
    return {"ROOT": synth.root, "OUT": builds("clips"), "demo/out": builds("clips"),
            "llava": build_tiny_llava(models / "tiny-llava"), "s3://bucket": bucket}


def _bind(command: str, places: dict, work: Path) -> list[str]:
    args = shlex.split(command)
    ingest = args[:2] == ["mpi-data", "ingest"]
    bound = []
    for i, a in enumerate(args):
        if a == "OUT" and ingest:
            a = str(work / "out")
        elif a.startswith("s3://bucket/builds/") and ingest:
            a = f"{places['s3://bucket']}/{work.name}/out"  # a new prefix per test, as OUT is a new folder
        elif a.startswith("s3://bucket/"):
            a = places["s3://bucket"] + a.removeprefix("s3://bucket")
        elif a == "DEST":
            a = str(work / "coco")
        elif a in ("ROOT", "OUT", "demo/out"):
            a = str(places[a])
        elif a.startswith(("demo/", "runs/")):
            a = str(work / a)
        elif a.startswith("/models/"):
            a = str(places["llava"])
        elif args[i - 1] == "--device" and a == "cuda":
            a = "cpu"
        elif args[i - 1] == "--dtype":
            a = "float32"
        elif args[i - 1] == "--nproc-per-node":
            a = "2"  # two CPU processes (gloo)
        bound.append(a)
    head = {"mpi-data": [sys.executable, "-m", "cli"], "torchrun": [sys.executable, "-m", "torch.distributed.run"]}
    return head[bound[0]] + bound[1:]


OWN_PROCESS = ("--engine ray", "pipelines/mpi-small.toml", "pipelines/mpi-base.toml")
"""What makes a command run in a process of its own: Ray (its connection is the process's), and recipes that name
their text encoder by a hub id (the Hugging Face cache and offline mode are read once per process)."""


def in_process(command: str) -> bool:
    """Whether `command` runs in this process (Typer's test runner, with the same environment) rather than in one
    of its own: an `mpi-data` command whose process proves nothing more, its imports already paid for here."""
    return command.startswith("mpi-data ") and not any(part in command for part in OWN_PROCESS)


def _run(args: list[str], env: dict | None = None, here: bool = False) -> subprocess.CompletedProcess:
    env = {"OMP_NUM_THREADS": "1", **(env or {})}
    if here:
        return cli_here(args[3:], env)  # args: python -m cli ARGS
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, **env})


def _same_run(command: str) -> str:
    """Commands that bind to the same run (`OUT` and `demo/out` are both the finished build) run once."""
    return command.replace("demo/out", "OUT")


RUN = [(i, c) for i, c in enumerate(COMMANDS) if rule_for(c).skip is None]
RUN = [(i, c) for i, c in RUN if next(j for j, d in RUN if _same_run(d) == _same_run(c)) == i]


LONG_COMMANDS = ("torchrun ",)


@pytest.mark.parametrize("command", [pytest.param(c, marks=[pytest.mark.long] if c.startswith(LONG_COMMANDS) else [])
                                     for _, c in RUN], ids=[f"{i}:{c[:60]}" for i, c in RUN])
def test_readme_command_runs_as_written(command, places, hf_cache, tmp_path, request):
    args = _bind(command, places, tmp_path)
    if "--ray-address" in args:  # the cluster's head: two Ray nodes on this machine
        head = request.getfixturevalue("ray_cluster").address
        args = [head if a == "HEAD:6379" else a for a in args]
    env = {"HF_HUB_CACHE": str(hf_cache), "HF_HUB_OFFLINE": "1", "MPI_DATA_STAGING": str(tmp_path / "staging")}
    if " train " in f" {command} ":
        args += TINY_TRAIN
    if command.startswith("torchrun"):
        args[3:3] = ["--master-addr", "127.0.0.1", "--master-port", str(_free_port())]
        # two ViT-B processes on two cores take minutes; the launch path is the same with the tiny model, and
        # tests/train/test_config.py loads the base recipe itself
        args = [TINY_CONFIG if a.startswith("pipelines/mpi-") else a for a in args]
    if "--backend openai" in command:
        from tests.autolabel.fake_server import FakeChatServer, say

        with FakeChatServer(say("picks up a cup")) as server:
            args = [server.url if a == "http://localhost:8000/v1" else a for a in args]
            res = _run(args, env, here=in_process(command))
    else:
        res = _run(args, env, here=in_process(command))
    assert res.returncode == 0, f"{command}\n→ {shlex.join(args)}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr


@pytest.mark.long
def test_resume_command_continues_a_run(places, tmp_path):
    """`mpi-data train ... --resume`: the `...` is the command that started the run, here cut short after step 1
    (its step-1 checkpoint made last.pt again); `... --resume --max-steps N --extend-schedule` then trains on."""
    start = next(c for c in COMMANDS if c.startswith("mpi-data train") and "mpi-tiny" in c)
    assert any(c.startswith("mpi-data train ...") and c.endswith("--resume") for c in COMMANDS)
    extend = next(c for c in COMMANDS if c.startswith("mpi-data train ...") and c.endswith("--extend-schedule"))
    args = _bind(start, places, tmp_path) + TINY_TRAIN
    two = [*args[:-len(TINY_TRAIN)], *TINY_TRAIN[:1], "2", *TINY_TRAIN[2:]]
    assert _run(two, here=True).returncode == 0
    run = Path(two[two.index("--run-dir") + 1])
    shutil.copy(run / "ckpt-0000001.pt", run / "last.pt")
    res = _run([*two, "--resume"], here=True)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "trained 2/2 steps" in " ".join(res.stderr.split())
    flags = shlex.split(extend)[3:]  # --resume --max-steps N --extend-schedule, N cut to 3 steps here
    res = _run([*two, *flags[:2], "3", *flags[3:]], here=True)
    assert res.returncode == 0, res.stderr[-3000:]
    text = " ".join(res.stderr.split())
    assert "--extend-schedule: 2 -> 3 total steps" in text and "trained 3/3 steps" in text


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_between_pages_resolve(page):
    """Every relative link of the README and docs/ names a file that exists and, with `#`, one of its headings."""
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        file, _, anchor = target.partition("#")
        linked = (page.parent / file).resolve() if file else page
        assert linked.is_file(), f"{page.name}: link {target!r} names no file"
        if anchor:
            headings = re.findall(r"^#+ (.+)$", linked.read_text(), flags=re.M)
            assert anchor in {_anchor(h) for h in headings}, f"{page.name}: link {target!r} names no heading"
