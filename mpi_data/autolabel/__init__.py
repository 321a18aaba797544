"""Auto-labelling of built datasets: VLM captions (and zero-shot object boxes) with provenance, into a new version.

    from mpi_data.autolabel import AutolabelConfig, autolabel
    result = autolabel(AutolabelConfig(src=Path("out"), out=Path("out-auto"), model="/models/Qwen2-VL-2B-Instruct"))

Modules, in the order a run uses them:
  config.py    AutolabelConfig (the one config; `fingerprint()` is what index.json records)
  captions.py  templates, answer clean-up, provenance, `select_caption` (pure text; no torch)
  backend.py   the request/answer types and the backend factory
  local.py     transformers `image-text-to-text` pipeline backend
  server.py    OpenAI-compatible chat-completions backend (urllib, threads, retries)
  boxes.py     zero-shot object boxes (OWL-ViT / OWLv2 / Grounding DINO)
  cache.py     the JSONL answer cache a rerun resumes from
  run.py       `autolabel(cfg)`: the phases and the output folder
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpi_data.autolabel.captions import Failure, select_caption
from mpi_data.autolabel.config import AutolabelConfig
from mpi_data.records import in_fraction

if TYPE_CHECKING:
    from mpi_data.autolabel.run import AutolabelResult, LabelFailure, autolabel

_RUN = ("AutolabelResult", "LabelFailure", "autolabel")


def __getattr__(name: str):
    # the run pulls in the shard writers (pyarrow, datasets); `select_caption` alone should not
    if name in _RUN:
        from mpi_data.autolabel import run

        return getattr(run, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AutolabelConfig",
    "AutolabelResult",
    "Failure",
    "LabelFailure",
    "autolabel",
    "in_fraction",
    "select_caption",
]
