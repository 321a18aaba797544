"""arch="official" against outputs of the unmodified official MPI code (data/official_mpi/README.md says how each
file was made): the same state_dict gives the same features, pre-training outputs and losses; the released
MPI-Small/Base key listings map onto our keys and shapes exactly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from mpi_data.model import load_encoder, save_checkpoint
from mpi_data.model.api import build_model
from mpi_data.model.checkpoint import official_config, read_any_checkpoint
from mpi_data.model.config import ModelConfig
from mpi_data.model.official import OfficialMPI
from mpi_data.model.preprocess import prepare_images, preprocess
from tests.model.official_data import (
    DATA,
    FIXTURE,
    TOKENS_ATOL,
    feature_pairs,
    pretrain_frames,
    write_released_folder,
)

LOSS_ATOL = 1e-6


@pytest.fixture(scope="module")
def released(tmp_path_factory) -> Path:
    state = load_file(DATA / "model.safetensors")
    return write_released_folder(tmp_path_factory.mktemp("ckpt"), state, FIXTURE["constructor_kwargs"],
                                 str(DATA / "distilbert"))


@pytest.fixture(scope="module")
def official(released) -> OfficialMPI:
    return load_encoder(released, with_text=True)


@pytest.fixture(scope="module")
def outputs() -> dict:
    return load_file(DATA / "outputs.safetensors")


@pytest.fixture(scope="module")
def inputs() -> dict:
    return load_file(DATA / "inputs.safetensors")


@pytest.fixture(scope="module")
def hooks() -> dict:
    return load_file(DATA / "intermediates.safetensors")


def close(ours: torch.Tensor, theirs: torch.Tensor, atol: float = TOKENS_ATOL) -> None:
    torch.testing.assert_close(ours.double(), theirs.double(), rtol=0, atol=atol)


# ---- loading --------------------------------------------------------------------------------------------------------

def test_released_folder_loads_into_the_official_arch_strictly(released, official):
    cfg, state, ours = read_any_checkpoint(released)
    assert ours is None and cfg.arch == "official"
    assert (cfg.encoder_width, cfg.encoder_depth, cfg.encoder_heads) == (192, 2, 6)
    assert (cfg.decoder_width, cfg.decoder_depth, cfg.decoder_heads) == (96, 2, 6)
    assert isinstance(official, OfficialMPI) and not official.training
    fixture = load_file(DATA / "model.safetensors")
    loaded = official.state_dict()
    assert loaded.keys() == fixture.keys()
    assert all(torch.equal(loaded[k], v) and loaded[k].dtype == v.dtype for k, v in fixture.items())
    # the .pt inside the folder names the same checkpoint
    assert read_any_checkpoint(next(released.glob("*.pt")))[0] == cfg
    # without text the language model is neither built nor needed; the visual features are the same
    visual = load_encoder(released)
    assert visual.lm is None and visual.lang2encoder is None
    torch.testing.assert_close(visual.encode(feature_pairs(), prepared=True),
                               official.encode(feature_pairs(), prepared=True), rtol=0, atol=0)


def test_reference_boxes_are_the_official_ones(official, outputs):
    assert torch.equal(official.reference_boxes, outputs["reference_boxes"])


@pytest.mark.parametrize("size", ["small", "base"])
def test_released_key_listings_map_onto_ours_exactly(size, tmp_path):
    listing = json.loads((DATA / f"state_dict_keys_mpi_{size}.json").read_text())
    from transformers import DistilBertConfig

    DistilBertConfig(**listing["lm_config"]).save_pretrained(tmp_path / "distilbert")
    kwargs = listing["constructor_kwargs"]
    cfg = official_config(write_released_folder(tmp_path, {}, kwargs, str(tmp_path / "distilbert"), size)
                          / f"MPI-{size}.json")
    with torch.device("meta"):
        model = OfficialMPI(cfg, text_weights=False)
    state = model.state_dict()
    assert {k: list(v.shape) for k, v in state.items()} == {k: v["shape"] for k, v in listing["keys"].items()}
    assert {k: str(v.dtype).removeprefix("torch.") for k, v in state.items()} == \
        {k: v["dtype"] for k, v in listing["keys"].items()}
    params = dict(model.named_parameters())
    for key, entry in listing["keys"].items():
        assert (key in params) == (entry["kind"] == "parameter"), key
        if key in params and not key.startswith("lm."):
            assert params[key].requires_grad == entry["requires_grad_at_construction"], key
    summary = listing["summary"]
    assert sum(p.numel() for k, p in params.items() if not k.startswith("lm.")) == summary["n_params_excluding_lm"]
    assert model.num_parameters() == summary["n_params_trainable_excluding_lm"]
    released = {k: torch.empty(v["shape"], dtype=getattr(torch, v["dtype"]), device="meta")
                for k, v in listing["keys"].items()}
    model.load_state_dict(released, strict=True, assign=True)


# ---- the feature path -----------------------------------------------------------------------------------------------

def test_features_match_the_official_representations(official, outputs, inputs, hooks):
    captions = FIXTURE["feature_captions"]
    pooled, tokens = official.encode(feature_pairs(), text=captions, prepared=True)
    D, N = official.cfg.encoder_width, official.cfg.num_patches
    close(pooled[:, :D], outputs["feat_agg_vis"])
    close(pooled[:, D:], outputs["feat_agg_lang"])
    close(tokens[:, :N], outputs["feat_patch_tokens"])
    close(tokens[:, N:], outputs["feat_lang_tokens"])
    # the official tokenisation, and the sub-modules where a difference would start
    out = official.features(prepare_images(feature_pairs(), 224, prepared=True), inputs["feat_lang_input_ids"],
                            inputs["feat_lang_attention_mask"])
    close(out["tokens"], hooks["feat_lang/temporal_attn_norm#0"])
    close(out["lang_aggregate"], hooks["feat_lang/token_aggregate#0"])
    close(out["aggregate"], hooks["feat_lang/token_aggregate#1"])
    close(official.lm(input_ids=inputs["feat_lang_input_ids"], attention_mask=inputs["feat_lang_attention_mask"])
          .last_hidden_state, hooks["feat_lang/lm#0.last_hidden_state"])
    # without language: the visual part alone, unchanged
    pooled_v, tokens_v = official.encode(feature_pairs(), prepared=True)
    assert torch.equal(pooled_v, pooled[:, :D]) and torch.equal(tokens_v, tokens[:, :N])


def test_the_official_evaluation_preprocessing(official):
    raw = load_file(DATA / "preprocess.safetensors")
    images = np.load(DATA / "images_uint8.npy")
    expected = preprocess(torch.from_numpy(images).permute(0, 3, 1, 2))        # == feat_imgs[:, 0] exactly
    franka, teaser = raw["franka_asset_rgb_uint8"], raw["teaser_transition_rgb_uint8"]   # 256x256, 200x240
    # numpy or torch, HWC or CHW, any size, one image at a time or as a list: Resize(256) + CenterCrop(224)
    assert torch.equal(prepare_images(franka.numpy(), 224)[0, 0], expected[0])
    assert torch.equal(prepare_images(teaser.permute(2, 0, 1), 224)[0, 1], expected[1])
    listed = prepare_images([franka, teaser.numpy()], 224)
    assert listed.shape == (2, 2, 3, 224, 224) and torch.equal(listed[:, 0], expected)
    # float in [0, 1] is resized in float: within a uint8 rounding step of the uint8 path
    close(prepare_images(teaser.float() / 255, 224)[0, 0], expected[1], atol=1.5 / 255 / 0.224)
    # a single image is duplicated into both frames, as the official evaluation does
    one, _ = official.encode(teaser.numpy())
    pair, _ = official.encode(np.stack([images[1], images[1]])[None], prepared=True)
    torch.testing.assert_close(one, pair)


def test_feature_api_errors_name_the_problem(official):
    with pytest.raises(ValueError, match="prepared=True"):
        official.encode(np.zeros((200, 240, 3), np.uint8), prepared=True)
    with pytest.raises(ValueError, match="RGB"):
        official.encode(np.zeros((64, 64), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        official.encode(np.full((64, 64, 3), 2.0, np.float32))
    with pytest.raises(ValueError, match="narrations for 2 samples"):
        official.encode(np.zeros((2, 64, 64, 3), np.uint8), text=["a", "b", "c"])


# ---- pre-training ---------------------------------------------------------------------------------------------------

def test_pretraining_forward_matches_official_outputs_and_losses(official, outputs, inputs, hooks):
    frames = pretrain_frames()
    with torch.no_grad():
        enc = official.forward_encoder(preprocess(frames[:, :2]), inputs["pre_lang"][:, 0],
                                       inputs["pre_lang_mask"][:, 0], inputs["pre_task_flag"])
        reconstructions, boxes = official.forward_decoder(enc)
        losses = official.losses(enc, reconstructions, boxes, preprocess(frames[:, 2]), inputs["pre_box_target"])
        image, text, logits = official.contrastive(enc["aggregate"], enc["lang_aggregate"])
    close(enc["queries"], outputs["pre_reconstruction_queries"])
    close(enc["aggregate"], outputs["pre_agg_vis"])
    close(enc["lang_aggregate"], outputs["pre_agg_lang"])
    close(enc["aggregate"], hooks["pretrain/token_aggregate#0"])
    for layer, det in enumerate(enc["det_queries"]):
        close(det, outputs[f"pre_det_query_layer{layer}"])
        close(det, hooks[f"pretrain/MotionFormer.{layer}#0.1"])
    close(reconstructions, outputs["pre_reconstructions"])
    close(boxes.reshape(-1, 4), outputs["pre_box_pred"])
    close(image, outputs["pre_image_embeddings"])
    close(text, outputs["pre_text_embeddings"])
    close(logits, outputs["pre_contrastive_logits"])
    official_losses = {k: v["value"] for k, v in FIXTURE["losses"].items()}
    for ours, theirs in [("loss", "loss"), ("loss_pred", "rec_loss"), ("loss_det", "box_loss"),
                         ("loss_con", "contra_loss"), ("loss_det_giou", "box_giou_loss"),
                         ("loss_det_l1", "box_l1_loss")]:
        assert losses[ours].item() == pytest.approx(official_losses[theirs], abs=LOSS_ATOL), ours
    assert losses["loss"].dtype == torch.float64     # as the official sum with the float64 L1 term


def test_loader_batch_gives_the_official_losses(official, inputs):
    """The trainer's batch contract (uint8 frames, slots, image boxes) reaches the same losses and boxes."""
    frames, flag, target = pretrain_frames(), inputs["pre_task_flag"], inputs["pre_box_target"]
    seen = torch.where(flag, 1, 2)
    image_box = torch.cat([1 - target[:, :1], target[:, 1:]], dim=1)   # the official target mirrors cx
    batch = {"inputs": frames[:, :2], "seen_slot": seen, "target": frames[:, 2], "target_slot": 3 - seen,
             "box": image_box, "input_ids": inputs["pre_lang"][:, 0], "attention_mask": inputs["pre_lang_mask"][:, 0]}
    with torch.no_grad():
        out = official(batch)
    assert out["loss"].item() == pytest.approx(FIXTURE["losses"]["loss"]["value"], abs=LOSS_ATOL)
    assert out["boxes"].shape == (3, 2, 4) and torch.equal(out["box"], out["boxes"][-1])
    one = {k: v[:1] for k, v in batch.items()}                        # batch of one: no squeeze trap
    with torch.no_grad():
        assert torch.isfinite(official(one)["loss"])


def test_training_mode_trains_only_the_official_trainables(official, inputs):
    model = build_model(official.cfg, text_weights=False)
    model.load_state_dict(official.state_dict())
    model.train()
    assert not model.lm.training
    optimizer = model.configure_optimizer(lr=1e-3)
    frames, flag = pretrain_frames(), inputs["pre_task_flag"]
    seen = torch.where(flag, 1, 2)
    batch = {"inputs": frames[:, :2], "seen_slot": seen, "target": frames[:, 2], "target_slot": 3 - seen,
             "box": torch.rand(2, 4) * 0.5 + 0.25, "input_ids": inputs["pre_lang"][:, 0],
             "attention_mask": inputs["pre_lang_mask"][:, 0]}
    model(batch)["loss"].backward()
    optimizer.step()
    after = model.state_dict()
    before = official.state_dict()
    frozen = [k for k in before if k.startswith("lm.") or k in ("encoder_pe", "decoder_pe")]
    assert len(frozen) > 2 and all(torch.equal(after[k], before[k]) for k in frozen)
    assert not torch.equal(after["encoder_blocks.0.attn.qkv.weight"], before["encoder_blocks.0.attn.qkv.weight"])


# ---- our checkpoints of the official arch ---------------------------------------------------------------------------

def test_our_checkpoint_of_the_official_arch_round_trips(official, tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", official, include_frozen_text=True)
    assert read_any_checkpoint(path)[2] is not None
    encoder = load_encoder(path)
    assert isinstance(encoder, OfficialMPI) and encoder.lm is None
    images = feature_pairs()
    torch.testing.assert_close(encoder.encode(images, prepared=True), official.encode(images, prepared=True))


def test_bad_checkpoints_and_configs_are_refused(released, tmp_path):
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    (lonely / "x.pt").write_bytes(next(released.glob("*.pt")).read_bytes())
    with pytest.raises(ValueError, match=r"no \*\.json"):
        load_encoder(lonely)
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "last.pt", load_encoder(released))
    with pytest.raises(ValueError, match="name our checkpoint file itself"):
        load_encoder(run)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a checkpoint torch can load safely"):
        load_encoder(tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="causality set with arch='official'"):
        ModelConfig(arch="official", causality="dual-frame")
    with pytest.raises(ValueError, match="is not an official MPI run config"):
        official_config(_write(tmp_path / "bad.json", {"model": {}}))


def _write(path: Path, obj: dict) -> Path:
    path.write_text(json.dumps(obj))
    return path


def test_bf16_autocast_keeps_the_losses_in_their_precision(official, inputs):
    """Under precision = "bf16" the forward runs in bfloat16; the losses are taken in float32 (the L1 term and the
    sum in float64, as the official code has them) and stay near the fp32 values."""
    frames, flag, target = pretrain_frames(), inputs["pre_task_flag"], inputs["pre_box_target"]
    seen = torch.where(flag, 1, 2)
    batch = {"inputs": frames[:, :2], "seen_slot": seen, "target": frames[:, 2], "target_slot": 3 - seen,
             "box": torch.cat([1 - target[:, :1], target[:, 1:]], dim=1), "input_ids": inputs["pre_lang"][:, 0],
             "attention_mask": inputs["pre_lang_mask"][:, 0]}
    with torch.no_grad():
        fp32 = official(batch)
        with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
            bf16 = official(batch)
    assert bf16["pred_patches"].dtype == torch.bfloat16  # autocast ran
    assert bf16["loss"].dtype == torch.float64 and bf16["loss_pred"].dtype == torch.float32
    for term in ("loss", "loss_pred", "loss_det", "loss_con"):
        assert bf16[term].item() == pytest.approx(fp32[term].item(), rel=0.05), term
