"""MPI end to end on tiny configs: outputs, gradients, ablation switches, optimizer, overfitting."""

import pytest
import torch

from mpi_data.model import PaperMPI
from mpi_data.model.causality import DeformableFusion, DualFrame

ALL_TERMS = {"loss_pred", "loss_det", "loss_con"}


def test_forward_outputs_and_no_nans(tiny_cfg, make_batch):
    cfg = tiny_cfg()
    model = PaperMPI(cfg)
    out = model(make_batch(cfg))
    assert ALL_TERMS <= out.keys()
    assert out["pred_patches"].shape == (4, cfg.num_patches, 16 * 16 * 3)
    assert out["boxes"].shape == (1 + cfg.decoder_depth, 4, 4) and out["box"].shape == (4, 4)
    assert ((out["boxes"] > 0) & (out["boxes"] < 1)).all()
    assert out["vision_embedding"].shape == out["language_embedding"].shape == (4, cfg.encoder_width)
    for key, value in out.items():
        assert torch.isfinite(value).all(), key
    torch.testing.assert_close(out["loss"], out["loss_pred"] + out["loss_det"] + out["loss_con"])


@pytest.mark.parametrize("overrides", [{}, {"decoder": "none"}, {"decoder": "prediction"}, {"decoder": "detection"},
                                       {"causality": "dual-frame"}, {"language": False},
                                       {"decoder": "detection", "causality": "dual-frame", "language": False}])
def test_every_trainable_parameter_gets_a_gradient(tiny_cfg, make_batch, overrides):
    cfg = tiny_cfg(**overrides)
    model = PaperMPI(cfg).train()
    model(make_batch(cfg))["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing
    # not merely rounding noise: a weight whose gradient is zero in exact arithmetic shows up as ~1e-10
    zero = [n for n, p in model.named_parameters() if p.requires_grad and not p.grad.abs().max() > 1e-6]
    assert not zero
    if cfg.language:
        text = model.encoder.text.model
        assert not text.training and all(p.grad is None and not p.requires_grad for p in text.parameters())


@pytest.mark.parametrize("decoder, terms", [("none", {"loss_pred"}), ("prediction", {"loss_pred"}),
                                            ("detection", {"loss_det"}), ("both", {"loss_pred", "loss_det"})])
def test_decoder_switch_selects_loss_terms(tiny_cfg, make_batch, decoder, terms):
    for language in (True, False):
        cfg = tiny_cfg(decoder=decoder, language=language)
        out = PaperMPI(cfg)(make_batch(cfg))
        expected = terms | ({"loss_con"} if language else set())
        assert ALL_TERMS & out.keys() == expected
        assert ("pred_patches" in out) == ("loss_pred" in terms)
        assert ("boxes" in out) == ("loss_det" in terms)


def test_detection_only_needs_no_target_and_prediction_only_no_box(tiny_cfg, make_batch):
    cfg = tiny_cfg(decoder="detection")
    batch = make_batch(cfg)
    del batch["target"]
    assert torch.isfinite(PaperMPI(cfg)(batch)["loss"])
    cfg = tiny_cfg(decoder="prediction")
    batch = make_batch(cfg)
    del batch["box"]
    model = PaperMPI(cfg)
    assert torch.isfinite(model(batch)["loss"])
    assert model.box_head_aggregate is None and model.box_head_decoder is None
    assert not any("det_from_q" in n or "box_head" in n or "det_query" in n for n, _ in model.named_parameters())


def test_dual_frame_has_no_deformable_params_and_decoder_sees_both_frames(tiny_cfg, make_batch):
    cfg = tiny_cfg(image_size=224, causality="dual-frame")
    model = PaperMPI(cfg)
    assert isinstance(model.encoder.fusion, DualFrame)
    assert not any("sampling_offsets" in n or "fusion" in n for n, _ in model.named_parameters())
    assert isinstance(PaperMPI(tiny_cfg()).encoder.fusion, DeformableFusion)
    seen = {}

    def record(module, args, output):
        seen["vis"] = args[0].shape

    hook = model.decoder.vis_proj.register_forward_hook(record)
    out = model(make_batch(cfg, batch_size=2))
    hook.remove()
    assert seen["vis"] == (2, 392, cfg.encoder_width)
    assert out["pred_patches"].shape == (2, 196, 768)


def test_language_off_never_calls_text_encoder(tiny_cfg, make_batch):
    cfg = tiny_cfg(language=False)
    model = PaperMPI(cfg)
    assert model.encoder.text is None
    assert not hasattr(model, "logit_scale")
    assert set(model.encoder.aggregator.latents) == {"vision"}
    assert not any(isinstance(m, torch.nn.Module) and "Bert" in type(m).__name__ for m in model.modules())
    batch = make_batch(cfg)
    batch["input_ids"] = None                        # would fail if anything read it
    out = model(batch)
    assert "loss_con" not in out and "language_embedding" not in out


def test_language_on_calls_frozen_text_encoder_once(tiny_cfg, make_batch):
    cfg = tiny_cfg()
    model = PaperMPI(cfg)
    calls = []
    model.encoder.text.model.register_forward_hook(lambda m, args, out: calls.append(1))
    model(make_batch(cfg))
    assert calls == [1]


def test_target_slot_changes_prediction(tiny_cfg, make_batch):
    cfg = tiny_cfg()
    model = PaperMPI(cfg).eval()
    batch = make_batch(cfg)
    swapped = {**batch, "target_slot": 3 - batch["target_slot"]}
    assert not torch.allclose(model(batch)["pred_patches"], model(swapped)["pred_patches"])


def test_float_and_uint8_inputs_agree(tiny_cfg, make_batch):
    cfg = tiny_cfg()
    model = PaperMPI(cfg).eval()
    batch = make_batch(cfg)
    as_float = {**batch, "inputs": batch["inputs"].float() / 255, "target": batch["target"].float() / 255}
    torch.testing.assert_close(model(batch)["loss"], model(as_float)["loss"])


def test_configure_optimizer_groups(tiny_cfg):
    model = PaperMPI(tiny_cfg())
    opt = model.configure_optimizer(lr=1e-3, weight_decay=0.05, betas=(0.9, 0.95))
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.05 and no_decay["weight_decay"] == 0.0 and decay["betas"] == (0.9, 0.95)
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim < 2 for p in no_decay["params"])
    in_opt = {id(p) for g in opt.param_groups for p in g["params"]}
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    assert in_opt == trainable
    assert not in_opt & {id(p) for p in model.encoder.text.model.parameters()}
    assert any(p is model.logit_scale for p in no_decay["params"])


def test_tiny_model_overfits_a_fixed_batch(tiny_cfg, make_batch):
    """Total loss falls >= 5x within 200 steps, and not only through InfoNCE: L_pred and L_det fall as well."""
    torch.manual_seed(0)
    cfg = tiny_cfg(image_size=32)
    model = PaperMPI(cfg).train()
    batch = make_batch(cfg, batch_size=4, seed=1)
    opt = model.configure_optimizer(lr=2e-3, weight_decay=0.0)
    first = None
    for step in range(200):
        out = model(batch)
        losses = {k: v.item() for k, v in out.items() if k.startswith("loss")}
        first = first or losses
        if (losses["loss"] < first["loss"] / 5 and losses["loss_pred"] < 0.8 * first["loss_pred"]
                and losses["loss_det"] < first["loss_det"] / 3):
            break
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
    assert losses["loss"] < first["loss"] / 5, (step, first, losses)
    assert losses["loss_pred"] < 0.8 * first["loss_pred"] and losses["loss_det"] < first["loss_det"] / 3
