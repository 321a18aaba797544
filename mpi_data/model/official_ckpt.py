"""Checkpoints of either kind: released official MPI weights and ours, told apart by their contents.

A released checkpoint (the official README's `checkpoints/mpi-small/`) is a folder holding a plain state_dict
`MPI-small-state_dict.pt` (keys may carry DDP's `module.` prefix; the frozen DistilBERT is included as `lm.*`) and
its run config `MPI-small.json`, whose `dataset` and `model` sections give the constructor arguments:

    dataset.resolution -> image_size            model.encoder_embed_dim -> encoder_width
    model.patch_size -> patch_size              model.encoder_depth / encoder_n_heads -> encoder_depth / heads
    model.mlp_ratio -> mlp_ratio                model.decoder_embed_dim / depth / n_heads -> decoder_*
    model.language_model -> text_encoder        (a local DistilBERT folder, or an id in the local HF cache)

As the official loader does, the first `*.pt` and the first `*.json` of the folder are used (sorted by name here,
so the choice is stable). The path may also name the `.pt` itself; the JSON is then looked up beside it. A folder
is always read as a released checkpoint: ours are named by their file (RUN/last.pt). The
DistilBERT folder needs only its `config.json` and tokenizer files when the state_dict carries `lm.*`.

Ours is a `torch.save`d dict with "model" and "model_config" (`features.checkpoint_dict`). Both load with
`torch.load(weights_only=True)`.
"""

from __future__ import annotations

import json
from pathlib import Path

from torch import Tensor

from .config import PAPER_ONLY_WIDTHS, ModelConfig
from .features import _strip_wrappers, load_into
from .official import FROZEN_LM_PREFIX, OfficialMPI

OFFICIAL_MARKER = "patch2embed.proj.weight"
"""A key every official MPI state_dict has and ours never has."""
LM_POSITION_IDS = "lm.embeddings.position_ids"
"""A constant buffer older transformers versions saved with DistilBERT; rebuilt by the model, so dropped."""


def is_official_state(obj: object) -> bool:
    """Whether a loaded object is an official MPI state_dict (tensors keyed like `patch2embed.proj.weight`)."""
    return (isinstance(obj, dict) and bool(obj) and all(isinstance(v, Tensor) for v in obj.values())
            and OFFICIAL_MARKER in _strip_wrappers(obj))


def _first(folder: Path, pattern: str, what: str) -> Path:
    found = sorted(folder.glob(pattern))
    if not found:
        raise ValueError(f"{folder}: no {pattern} file ({what}); a released MPI checkpoint folder holds "
                         "MPI-<size>-state_dict.pt and MPI-<size>.json")
    return found[0]


def official_config(json_path: str | Path, text_encoder: str | None = None) -> ModelConfig:
    """The `arch="official"` ModelConfig of a released run config (`MPI-small.json`); see the module docstring.

    `text_encoder` overrides the JSON's `model.language_model` (the local DistilBERT folder).
    """
    json_path = Path(json_path)
    try:
        raw = json.loads(json_path.read_text())
        dataset, model = raw["dataset"], raw["model"]
        fields = dict(arch="official", image_size=dataset["resolution"], patch_size=model["patch_size"],
                      encoder_width=model["encoder_embed_dim"], encoder_depth=model["encoder_depth"],
                      encoder_heads=model["encoder_n_heads"], decoder_width=model["decoder_embed_dim"],
                      decoder_depth=model["decoder_depth"], decoder_heads=model["decoder_n_heads"],
                      mlp_ratio=model.get("mlp_ratio", 4.0),
                      text_encoder=text_encoder or model["language_model"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{json_path} is not an official MPI run config (needs dataset.resolution and the "
                         f"model section's encoder/decoder sizes and language_model): {err!r}") from err
    return ModelConfig(**fields)


def read_any_checkpoint(path: str | Path, text_encoder: str | None = None
                        ) -> tuple[ModelConfig, dict[str, Tensor], dict | None]:
    """(config, state dict without wrapper prefixes, our whole checkpoint or None for an official one).

    `path` is our checkpoint file, a released folder, or the released `.pt` inside one; `text_encoder`
    overrides the text encoder the checkpoint names.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    pt = _first(path, "*.pt", "the state_dict") if path.is_dir() else path
    from mpi_data.train.checkpoint import load_checkpoint  # lazily: mpi_data.train imports this package

    obj = load_checkpoint(pt)
    if is_official_state(obj):
        cfg = official_config(_first(pt.parent, "*.json", "the run config"), text_encoder)
        state = {k: v for k, v in _strip_wrappers(obj).items() if k != LM_POSITION_IDS}
        return cfg, state, None
    if path.is_dir():
        raise ValueError(f"{path} is a folder whose {pt.name} is not an official state_dict; a folder is read as a "
                         "released checkpoint, so name our checkpoint file itself (e.g. RUN/last.pt)")
    if not isinstance(obj, dict) or "model" not in obj or "model_config" not in obj:
        raise ValueError(f"{pt} is not an MPI checkpoint: expected our dict with 'model' and 'model_config', or "
                         "an official state_dict (a released folder with its .pt and .json)")
    cfg = ModelConfig.model_validate(obj["model_config"])
    if text_encoder:
        cfg = cfg.model_copy(update={"text_encoder": text_encoder})
    return cfg, _strip_wrappers(obj["model"]), obj


def load_official_model(cfg: ModelConfig, state: dict[str, Tensor], with_text: bool = True) -> OfficialMPI:
    """An `OfficialMPI` with `state` loaded strictly; the text model is built from its config when `state`
    carries its `lm.*` weights, else loaded from its folder. Without text, `lm.*` and `lang2encoder.*` are unused."""
    has_lm = any(k.startswith(FROZEN_LM_PREFIX) for k in state)
    model = OfficialMPI(cfg, with_text=with_text, text_weights=not has_lm)
    if not with_text:
        state = {k: v for k, v in state.items() if not k.startswith((FROZEN_LM_PREFIX, "lang2encoder."))}
    load_into(model, state, FROZEN_LM_PREFIX)
    return model


NOT_ARCHITECTURE = ("text_encoder", "text_max_len", "temperature_init")
"""ModelConfig fields that do not change the weights' shapes or meaning: a run may set them differently."""


def read_init_weights(path: str | Path, cfg: ModelConfig) -> tuple[dict[str, Tensor], bool]:
    """(state dict, whether it carries the frozen text model) to start a run of architecture `cfg` from, read from
    our checkpoint or a released folder; refused with the differing fields when the architectures differ."""
    found, state, _ = read_any_checkpoint(path, cfg.text_encoder)
    ignore = set(NOT_ARCHITECTURE) | (set(PAPER_ONLY_WIDTHS) if cfg.arch == "official" else set())
    ours, theirs = cfg.model_dump(exclude=ignore), found.model_dump(exclude=ignore)
    differ = [f"{name}={theirs[name]!r} (the run has {ours[name]!r})" for name in ours if ours[name] != theirs[name]]
    if differ:
        raise ValueError(f"--init-from {path}: its architecture differs from the run's: {', '.join(differ)}; train "
                         "with the recipe of that model (pipelines/mpi-small.toml for MPI-Small, mpi-base.toml for "
                         "MPI-Base)")
    prefix = FROZEN_LM_PREFIX if cfg.arch == "official" else "encoder.text.model."
    return state, any(k.startswith(prefix) for k in state)
