"""`LoaderConfig`: how the training loader reads, samples and batches a build (pure pydantic, no torch), so that a
recipe is checked, and a command's help is built, without importing the loader."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class LoaderConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    batch_size: int = Field(64, ge=1, description="samples per batch per rank")
    p: float = Field(0.5, ge=0.0, le=1.0, description="P(alpha = 1): the target is trans and final is seen")
    det_target: Literal["unseen", "seen"] = Field("unseen", description="box of the target frame or of the seen one")
    caption_source: Literal["active", "human", "auto"] = Field(
        "active", description="which caption feeds the language branch: the active one, the human or the auto one"
    )
    text_max_len: int = Field(20, ge=2, le=512, description="tokens per caption, padded and truncated")
    image_size: int = Field(224, ge=16, description="side of the square images handed to the model")
    shuffle_buffer: int = Field(256, ge=1, description="samples in each consumer's shuffle buffer (1: no shuffle)")
    data_fraction: float = Field(1.0, gt=0.0, le=1.0, description="deterministic share of the split's samples")
    subset_seed: int = Field(0, description="seed of the data_fraction subset (same subset as autolabel --fraction)")
    seed: int = Field(21, description="seed of shard order, shuffle, alpha and crops")
    format: Literal["auto", "parquet", "wds"] = Field("auto", description="shard format to read")
    drop_last: bool = Field(False, description="cut each consumer's share to whole batches; the samples left out "
                                              "change from epoch to epoch")
    on_corrupt: Literal["stop", "skip"] = Field("stop", description="a shard or sample that fails its checks (sha256, "
                                                "size, sample count, decode, image size): stop with an error, or "
                                                "skip it and count it")
