"""The official-code fixture under data/official_mpi (its README.md says how each file was made) and helpers that
turn it into the forms our code reads: a released checkpoint folder, loader-style frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

DATA = Path(__file__).parent / "data" / "official_mpi"
FIXTURE = json.loads((DATA / "fixture.json").read_text())


def write_released_folder(root: Path, state: dict, kwargs: dict, language_model: str, name: str = "small") -> Path:
    """A checkpoint folder in the released layout: DDP-prefixed state_dict .pt and the run config .json."""
    folder = root / f"mpi-{name}"
    folder.mkdir(parents=True)
    torch.save({f"module.{k}": v for k, v in state.items()}, folder / f"MPI-{name}-state_dict.pt")
    dataset = {"resolution": kwargs["resolution"], "warmup_epochs": kwargs["warmup_epochs"],
               "max_epochs": kwargs["max_epochs"]}
    model = {k: v for k, v in kwargs.items() if k not in dataset} | {"language_model": language_model}
    (folder / f"MPI-{name}.json").write_text(json.dumps({"dataset": dataset, "model": model}))
    return folder


def feature_pairs() -> np.ndarray:
    """uint8 [2, 2, 224, 224, 3]: sample 0 = (img0, img0), sample 1 = (img0, img1), as `feat_imgs`."""
    images = np.load(DATA / "images_uint8.npy")
    return np.stack([np.stack([images[0], images[0]]), np.stack([images[0], images[1]])])


def pretrain_frames() -> torch.Tensor:
    """uint8 [2, 3, 3, 224, 224] (input 0, input 1, target) of the official dataset's two samples: the frames of
    ego4d_mini cropped as recorded and resized with PIL, before ToTensor (so /255 + Normalize give pre_imgs)."""
    info = json.loads((DATA / "ego4d_mini" / "info_clips.json").read_text())
    samples = []
    for sample in FIXTURE["pretrain_samples"]:
        action = info[sample["clip"]][0]
        names = ("pre_frame", "pnr_frame", "post_frame") if sample["task_flag"] else \
            ("pre_frame", "post_frame", "pnr_frame")
        samples.append(np.stack([np.asarray(Image.open(DATA / "ego4d_mini" / action[n]["path"]).convert("RGB")
                                            .crop(tuple(sample["crop_ltrb"])).resize((224, 224), Image.BILINEAR))
                                 for n in names]))
    return torch.from_numpy(np.stack(samples)).permute(0, 1, 4, 2, 3)
