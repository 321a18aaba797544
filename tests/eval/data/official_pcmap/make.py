"""Writes `official_pcmap.safetensors` of this folder from the official MPI evaluation code (see README.md):

    git clone https://github.com/OpenDriveLab/MPI official-mpi && git -C official-mpi checkout 5e89a1c
    python tests/eval/data/official_pcmap/make.py --official official-mpi

The official `PCAdaPolicy` (mpi_evaluation/franka_kitchen/MPIEval/utils/policy.py) is built as its
`make_bc_agent` builds it for a ViT (`hidden_sizes=()`), at a small width, every 1-D parameter and BatchNorm
statistic perturbed so that each shows in the outputs; its forward (`get_action_train`) is run in both of the
modes its training loop switches between.
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[3]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

WIDTH, HEADS, PROPRIO, ACTIONS, TOKENS, BATCH, SEED = 64, 2, 4, 4, 13, 8, 0


def official_policy_class(checkout: Path):
    import transformers  # noqa: F401  (imported before the shells, which it would take for torchvision)
    from train_step import official_class  # the official model's package shells

    official_class(checkout)  # imports mpi.models.util.transformer, which extraction.py takes its blocks from
    sys.path.insert(0, str(checkout / "mpi_evaluation" / "franka_kitchen"))
    from MPIEval.utils import policy

    return policy.PCAdaPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official", type=Path, required=True, help="a checkout of OpenDriveLab/MPI at 5e89a1c")
    args = ap.parse_args()
    from safetensors.torch import save_file

    PCAdaPolicy = official_policy_class(args.official)
    spec = types.SimpleNamespace(observation_dim=WIDTH, action_dim=ACTIONS)
    policy = PCAdaPolicy(spec, hidden_sizes=(), n_heads=HEADS, seed=SEED, proprio=PROPRIO)
    gen = torch.Generator().manual_seed(1)
    modules = {"adapter": policy.adapter, "proprio_projector": policy.proprio_projector, "model": policy.model}
    with torch.no_grad():
        for module in modules.values():
            for name, p in module.named_parameters():
                if p.ndim == 1:
                    p.add_(0.3 * torch.randn(p.shape, generator=gen))
        bn = policy.model.bn
        bn.running_mean.copy_(0.2 * torch.randn(WIDTH, generator=gen))
        bn.running_var.copy_(0.5 + torch.rand(WIDTH, generator=gen))
    mean = np.random.default_rng(2).normal(0, 0.3, ACTIONS).astype(np.float32)
    std = np.random.default_rng(3).uniform(0.1, 0.9, ACTIONS).astype(np.float32)
    policy.model.set_transformations(None, None, mean, std)
    state = {f"{part}.{k}": v.detach().clone() for part, m in modules.items() for k, v in m.state_dict().items()}
    state["model.out_shift"], state["model.out_scale"] = policy.model.out_shift, policy.model.out_scale

    tokens = torch.randn(BATCH, TOKENS, WIDTH, generator=gen)
    proprio = torch.randn(BATCH, PROPRIO, generator=gen)
    with torch.no_grad():
        policy.switch_mode("eval")   # BatchNorm on its running statistics
        eval_out = policy.get_action_train({"obs": tokens, "proprio": proprio})
        policy.switch_mode("train")  # BatchNorm on the batch's statistics
        train_out = policy.get_action_train({"obs": tokens, "proprio": proprio})
    tensors = {f"state.{k}": v.contiguous() for k, v in state.items()}
    tensors.update({"input.tokens": tokens, "input.proprio": proprio, "output.eval": eval_out.contiguous(),
                    "output.train": train_out.contiguous(),
                    "config": torch.tensor([WIDTH, HEADS, PROPRIO, ACTIONS, TOKENS, BATCH])})
    save_file(tensors, HERE / "official_pcmap.safetensors")
    print(f"wrote {HERE / 'official_pcmap.safetensors'}: {len(state)} state entries, outputs {tuple(eval_out.shape)}")


if __name__ == "__main__":
    main()
