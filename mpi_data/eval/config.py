"""The evaluation's settings: `MetaWorldConfig` and its `BCConfig` (pure pydantic: no torch, no Meta-World), so that
a grid or a command's help is checked and built without importing what the evaluation runs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

PAPER_TASKS = ("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3")
"""The five Meta-World tasks of the paper's evaluation (the R3M suite), in their v3 versions."""
POSITIONS = 50
"""Start positions MT1 makes per task."""
Quality = Literal["fast", "full"]
Features = Literal["aggregate", "tokens", "pcmap"]
Shift = Literal["none", "appearance"]


class BCConfig(BaseModel):
    """How the policy head is built and trained."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    hidden: int = Field(256, ge=1, le=65536, description="width of each hidden layer of the MLP head (R3M: 256; "
                        "the pcmap head has none)")
    layers: int = Field(2, ge=1, le=16, description="hidden layers of the MLP head (R3M: 2)")
    steps: int = Field(2000, ge=1, le=10_000_000, description="optimiser steps, Adam for the MLP head and AdamW "
                       "for pcmap (R3M and MPI: 20000, scored at the best evaluation; here the last policy is scored)")
    batch_size: int = Field(32, ge=1, le=1 << 20, description="samples per step (R3M: 32)")
    lr: float = Field(1e-3, gt=0, le=1.0, description="learning rate (R3M and MPI: 1e-3)")


class MetaWorldConfig(BaseModel):
    """Everything that decides a Meta-World evaluation's numbers."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tasks: tuple[str, ...] = Field(PAPER_TASKS, min_length=1, description="Meta-World v3 task names "
                                   "(default: the paper's five)")
    demos: int = Field(25, ge=1, le=POSITIONS - 1, description="scripted demonstrations per task, from start "
                       "positions 0 .. demos-1")
    episodes: int = Field(25, ge=1, le=POSITIONS - 1, description="evaluation episodes per task and seed, from the "
                          "held-out start positions 50-episodes .. 49")
    seeds: int = Field(3, ge=1, le=100, description="policies trained per task and encoder (seeds 0 .. seeds-1)")
    camera: str = Field("corner", min_length=1, description="Meta-World camera the frames are rendered from")
    image_size: int = Field(224, ge=16, le=1024, description="rendered frame side in pixels (the feature API's "
                            "evaluation preprocessing then resizes and centre-crops them for the encoder)")
    quality: Quality = Field("fast", description="rendering: fast (no shadows, no multisampling; about 7x less CPU "
                             "in software) or full (Meta-World's scene as it is)")
    horizon: int = Field(500, ge=1, le=500, description="evaluation episode length in steps (Meta-World: 500)")
    benchmark_seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of MT1's 50 start positions per task: 0 "
                                "for reported results; tune any setting (BC steps, learning rate, feature layer) on "
                                "another seed, whose positions are all different, never on 0")
    features: Features = Field("aggregate", description="what a frozen encoder gives the policy: aggregate (ṽ, "
                               "the paper's downstream representation, to an MLP), tokens (its fused patch tokens, "
                               "flattened, to an MLP) or pcmap (its whole token sequence, pooled by a "
                               "proprio-conditioned MAP block: the official MPI evaluation's policy for ViTs); "
                               "state and pixels have their own")
    shift: Shift = Field("none", description="evaluation episodes as the demonstrations look (none) or each with "
                         "a look of its own (appearance: lighting, floor, table and wall colours, a distractor on the "
                         "table; drawn per task and start position, the same for every row; the demonstrations "
                         "stay clean)")
    bc: BCConfig = Field(default_factory=BCConfig, description="policy head and its training")
    device: str = Field("cpu", min_length=1, description="torch device of the frozen encoders")

    @field_validator("tasks", mode="before")
    @classmethod
    def _listed(cls, v):
        if isinstance(v, str):
            v = [t for t in v.split(",") if t]
        return v

    @model_validator(mode="after")
    def _held_out(self) -> MetaWorldConfig:
        if self.demos + self.episodes > POSITIONS:
            raise ValueError(f"demos ({self.demos}) + episodes ({self.episodes}) > {POSITIONS}: Meta-World makes "
                             f"{POSITIONS} start positions per task and evaluation positions must be held out")
        twice = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
        if twice:
            raise ValueError(f"task(s) {twice} listed more than once")
        return self
