"""MPI pre-training: configuration, the training loop, the where-to-interact probe and the ablation grid.

config  TrainConfig (a model preset + overrides, the loader, optimisation), load_train_config, the ablation flags
loop    train(cfg, shards, run_dir, resume, on_step) in nanoGPT's order; lr_at; checkpoints; metrics; loss curve
probe   probe(checkpoint, shards): frozen encoder -> ridge box head on the trans frame's interaction box
ablate  ablate(shards, grid, run_root): one run per row of pipelines/ablations.toml, each probed, in a Markdown table
plot    the loss-curve PNG, drawn with OpenCV

`probe` and `ablate` are imported from their modules (`from mpi_data.train.probe import probe`), so that the
package attributes keep naming the modules.
"""

from mpi_data.train.config import ABLATIONS, TrainConfig, apply_ablation, load_train_config
from mpi_data.train.loop import Schedule, TrainResult, lr_at, train

__all__ = ["ABLATIONS", "Schedule", "TrainConfig", "TrainResult", "apply_ablation", "load_train_config", "lr_at",
           "train"]
