"""The caption backend a config names: a local transformers model, or a client of an OpenAI-compatible server.

Each backend is imported only when it is asked for, so a server run never imports torch or transformers.
"""

from __future__ import annotations

from mpi_data.autolabel.backend import Captioner
from mpi_data.autolabel.config import AutolabelConfig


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
