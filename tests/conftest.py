"""Session fixtures shared by the test folders: one synthetic Ego4D root and builds made from it."""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from mpi_data.synth import SynthConfig, generate

pytest_plugins = ["tests.ray_cluster"]  # the `ray_cluster` fixture: two Ray nodes on this machine

SMALL = {"num_videos": 2, "video_seconds": 40}
VAL_FRACTION = 0.3  # puts one of the two synthetic videos (seed 0) in val


def one_line(e: pytest.ExceptionInfo, *parts: str) -> str:
    """The message of a raised error, checked to be one short line holding every one of `parts`."""
    message = str(e.value)
    assert "\n" not in message and len(message) < 500, message
    for part in parts:
        assert part in message, message
    return message


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """First the tests that run Ray (one cluster serves them, and stops after them), then those marked `long`, then
    the rest in their order: with one pytest worker per core, the run does not end waiting on a long test that
    started last."""
    from tests.ray_cluster import uses_ray

    items.sort(key=lambda item: (not uses_ray(item), item.get_closest_marker("long") is None))


@dataclass
class SynthRoot:
    cfg: SynthConfig
    root: Path
    truth_path: Path
    truth: dict[str, Any]

    def load(self, rel: str) -> Any:
        return json.loads((self.root / rel).read_text())


def back_to_time_sharing() -> int:
    """Put this thread back on the default time-sharing scheduler; the policy it was on. A library that makes a
    thread real-time (SVT-AV1's encoder does so to the thread that runs it, when run as root) passes that to every
    process started from it after: two busy real-time children hold both cores, and the test that would stop them
    never runs again."""
    policy = os.sched_getscheduler(0)
    if policy != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return policy


@pytest.fixture(autouse=True)
def time_shared():
    """Every test leaves its process on the default scheduler (`back_to_time_sharing`)."""
    yield
    policy = back_to_time_sharing()
    if policy != os.SCHED_OTHER:
        pytest.fail(f"the test left this process on scheduling policy {policy} (SCHED_OTHER is {os.SCHED_OTHER})")


@pytest.fixture(autouse=True)
def single_thread():
    """Tiny models run fastest on one thread, and much slower when a shared CPU is oversubscribed."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def synth(tmp_path_factory: pytest.TempPathFactory) -> SynthRoot:
    root = tmp_path_factory.mktemp("synth_root")
    cfg = SynthConfig(root=root, **SMALL)
    truth_path = generate(cfg)
    return SynthRoot(cfg, root, truth_path, json.loads(truth_path.read_text()))


@pytest.fixture(scope="session")
def builds(synth: SynthRoot, tmp_path_factory: pytest.TempPathFactory):
    """Full builds of the synthetic root, one per video kind, made on first use."""
    from mpi_data.engines import EngineConfig
    from mpi_data.ingest import ingest
    from mpi_data.ingest.config import IngestConfig, Recipe

    made: dict[str, Path] = {}

    def get(videos: str = "clips") -> Path:
        if videos not in made:
            out = tmp_path_factory.mktemp(f"build_{videos}")
            recipe = Recipe(ingest=IngestConfig(root=synth.root, videos=videos, val_fraction=VAL_FRACTION))
            ingest(recipe, out, engine=EngineConfig(workers=2))
            made[videos] = out
        return made[videos]

    return get


@pytest.fixture(scope="session")
def tiny_text_encoder(tmp_path_factory) -> str:
    """Folder with a 1-layer, 32-wide random BertModel and the bundled MiniLM tokenizer (same vocabulary)."""
    import torch
    from transformers import BertConfig, BertModel

    from mpi_data.model.text import load_tokenizer

    folder = tmp_path_factory.mktemp("tiny_bert")
    tokenizer = load_tokenizer()
    torch.manual_seed(0)
    config = BertConfig(vocab_size=tokenizer.vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                        intermediate_size=64, max_position_embeddings=64)
    BertModel(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return str(folder)


@pytest.fixture(scope="session")
def s3():
    """A local S3 endpoint (moto server) that s3fs reaches over HTTP, with this process's AWS variables set to it."""
    from tests.s3 import start_s3

    server = start_s3()
    try:
        with environ(server.env):
            yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def hf_cache(tmp_path_factory) -> Path:
    """A local Hugging Face cache holding a tiny random DistilBERT under the id the big recipes name (offline); a
    process started with HF_HUB_CACHE pointing at it and HF_HUB_OFFLINE=1 loads it by that id."""
    from transformers import AutoTokenizer, DistilBertConfig, DistilBertModel

    src = Path(__file__).parent / "model/data/official_mpi/distilbert"
    cache = tmp_path_factory.mktemp("hf_cache")
    repo, revision = cache / "models--distilbert-base-uncased", "0" * 40
    snapshot = repo / "snapshots" / revision
    DistilBertModel(DistilBertConfig.from_pretrained(src)).save_pretrained(snapshot)
    AutoTokenizer.from_pretrained(src).save_pretrained(snapshot)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(revision)
    return cache


@pytest.fixture(scope="session")
def metaworld():
    """The imported `metaworld` module, for the evaluation's and the robot world's tests. Where headless rendering
    cannot start they skip with the reason, except on CI, where such a machine fails them."""
    from mpi_data.eval.metaworld import RenderingUnavailable, import_metaworld

    try:
        return import_metaworld()
    except RenderingUnavailable as err:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"Meta-World cannot render here: {err}")


@contextlib.contextmanager
def environ(env: dict[str, str]):
    """`env` set in this process's environment for the block; every variable is as it was after."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
