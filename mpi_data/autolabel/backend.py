"""What a caption backend takes and gives back (`captioners.make_captioner` picks a backend from the config).

A backend is an object with `stream(requests) -> Iterator[(CaptionRequest, Answer)]`: it may answer out of order
(a server backend yields as replies arrive) and never raises for one sample; a failure is an `Answer` with `error`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

from mpi_data.autolabel.captions import TRANSIENT, Failure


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
