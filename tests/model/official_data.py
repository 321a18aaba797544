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
TOKENS_ATOL = 1e-5     # float32 rounding of the official run (its float64 rerun differs by up to 4.4e-6)
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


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


def feature_inputs() -> torch.Tensor:
    """float32 [2, 2, 3, 224, 224]: the official `feat_imgs`, rebuilt as the official evaluation transform ends
    (ToTensor: /255; Normalize: - mean, / std), bit for bit."""
    x = torch.from_numpy(feature_pairs()).permute(0, 1, 4, 2, 3).float().div(255)
    return x.sub(torch.tensor(IMAGENET_MEAN).view(3, 1, 1)).div(torch.tensor(IMAGENET_STD).view(3, 1, 1))


def official_representations(outputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """[2, 218, D]: the official `get_representations(feat_imgs, captions, with_lang_tokens=True)`, laid out as
    [196 patch tokens | aggregated visual | 20 language tokens | aggregated language] (the fixture stores the parts);
    its first 197 tokens are the output with `language=None`."""
    return torch.cat([outputs["feat_patch_tokens"], outputs["feat_agg_vis"][:, None], outputs["feat_lang_tokens"],
                      outputs["feat_agg_lang"][:, None]], dim=1)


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
