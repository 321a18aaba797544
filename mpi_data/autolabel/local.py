"""Caption backend for a local model folder, through the transformers `image-text-to-text` pipeline.

Chat models (the processor has a chat template: Qwen2-VL, LLaVA, Idefics, SmolVLM, ...) get one user message with the
images and the rendered prompt; they take `pair` or `side-by-side`. Models without a chat template (BLIP, GIT, ...)
get one image and the prompt as a text prefix, so they need `side-by-side`. Batches go through the pipeline in one
call each; a batch that raises is retried sample by sample, so one bad sample costs only itself.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from itertools import islice

from mpi_data.autolabel.backend import Answer, CaptionRequest
from mpi_data.autolabel.captions import Failure
from mpi_data.autolabel.images import model_images

log = logging.getLogger(__name__)


def resolve_device(device: str) -> str:
    import torch

    if device != "auto":
        return device
    if torch.cuda.is_available():
        return "cuda"
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return "mps"
    return "cpu"


def torch_dtype(dtype: str):
    import torch

    return "auto" if dtype == "auto" else getattr(torch, dtype)


def batched(items: Iterable, n: int) -> Iterator[list]:
    it = iter(items)
    while batch := list(islice(it, n)):
        yield batch


class TransformersCaptioner:
    """Captions with any local image-text-to-text model folder."""

    def __init__(self, model: str, *, device: str = "auto", dtype: str = "auto", image_mode: str = "pair",
                 batch_size: int = 8, max_new_tokens: int = 48, temperature: float = 0.0):
        from transformers import pipeline

        try:
            self.pipe = pipeline("image-text-to-text", model=model, device=resolve_device(device),
                                 dtype=torch_dtype(dtype))
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"cannot load {model!r} as an image-text-to-text model: {e}; pass a local folder with "
                             "config.json, weights and processor files of a vision-language model") from e
        self.chat = getattr(self.pipe.processor, "chat_template", None) is not None
        if not self.chat and image_mode == "pair":
            raise ValueError(f"{model!r} has no chat template, so it takes one image per prompt; use "
                             "image_mode='side-by-side' (init and final frames in one image)")
        tok = getattr(self.pipe.processor, "tokenizer", None)
        if tok is not None and tok.pad_token_id is None and tok.eos_token is not None:
            tok.pad_token = tok.eos_token  # batched generation pads
        self.image_mode = image_mode
        self.batch_size = batch_size
        self.max_new_tokens = max_new_tokens
        self.generate_kwargs = ({"do_sample": True, "temperature": temperature} if temperature > 0
                                else {"do_sample": False})

    def stream(self, requests: Iterable[CaptionRequest]) -> Iterator[tuple[CaptionRequest, Answer]]:
        for batch in batched(requests, self.batch_size):
            yield from zip(batch, self._answer(batch), strict=True)

    def close(self) -> None:
        self.pipe = None

    def _answer(self, batch: list[CaptionRequest]) -> list[Answer]:
        try:
            return [Answer(text=t) for t in self._generate(batch)]
        except Exception as e:  # noqa: BLE001 - a model failure is a per-sample finding, never a stopped run
            if len(batch) == 1:
                log.warning("caption of %s failed: %r", batch[0].sample_id, e)
                return [Answer(error=Failure.model_error, detail=f"{type(e).__name__}: {e}"[:300])]
            return [a for r in batch for a in self._answer([r])]

    def _generate(self, batch: list[CaptionRequest]) -> list[str]:
        images = [model_images(r.init, r.final, self.image_mode) for r in batch]
        kwargs = {"max_new_tokens": self.max_new_tokens, "return_full_text": False,
                  "generate_kwargs": dict(self.generate_kwargs)}
        if self.chat:
            chats = [[{"role": "user", "content": [*({"type": "image", "image": im} for im in ims),
                                                   {"type": "text", "text": r.prompt}]}]
                     for r, ims in zip(batch, images, strict=True)]
            outs = self.pipe(text=chats, batch_size=len(batch), **kwargs)
        else:
            outs = self.pipe(images=[ims[0] for ims in images], text=[r.prompt for r in batch], **kwargs)
        if len(outs) != len(batch):
            raise RuntimeError(f"pipeline returned {len(outs)} answers for {len(batch)} prompts")
        texts = []
        for o in outs:
            o = o[0] if isinstance(o, list) else o
            t = o["generated_text"]
            if isinstance(t, list):  # a chat continued with an assistant message
                t = t[-1]["content"] if t and isinstance(t[-1], dict) else ""
            texts.append(t if isinstance(t, str) else str(t))
        return texts
