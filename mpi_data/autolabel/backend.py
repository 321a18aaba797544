"""What a caption backend takes and gives back, and the factory that picks one from the config.

A backend is an object with `stream(requests) -> Iterator[(CaptionRequest, Answer)]`: it may answer out of order
(a server backend yields as replies arrive) and never raises for one sample; a failure is an `Answer` with `error`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

from mpi_data.autolabel.captions import TRANSIENT, Failure
from mpi_data.autolabel.config import AutolabelConfig


@dataclass(frozen=True)
class CaptionRequest:
    sample_id: str
    prompt: str
    init: bytes  # encoded stored images
    final: bytes


@dataclass(frozen=True)
class Answer:
    text: str | None = None  # the raw answer, before clean-up
    error: Failure | None = None
    detail: str = ""
    attempts: int = 1

    @property
    def transient(self) -> bool:
        return self.error in TRANSIENT


class Captioner(Protocol):
    def stream(self, requests: Iterable[CaptionRequest]) -> Iterator[tuple[CaptionRequest, Answer]]: ...

    def close(self) -> None: ...


def make_captioner(cfg: AutolabelConfig) -> Captioner:
    if cfg.backend == "transformers":
        from mpi_data.autolabel.local import TransformersCaptioner

        return TransformersCaptioner(cfg.model, device=cfg.device, dtype=cfg.dtype, image_mode=cfg.image_mode,
                                     batch_size=cfg.batch_size, max_new_tokens=cfg.max_new_tokens,
                                     temperature=cfg.temperature)
    from mpi_data.autolabel.server import ChatClient, OpenAICaptioner

    client = ChatClient.from_config(cfg)
    return OpenAICaptioner(client, image_mode=cfg.image_mode, concurrency=cfg.concurrency,
                           max_tokens=cfg.max_new_tokens, temperature=cfg.temperature)
