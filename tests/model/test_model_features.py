import pytest
import torch

from mpi_data.model import PaperMPI, load_encoder, load_model, save_checkpoint
from mpi_data.model.checkpoint import checkpoint_dict
from mpi_data.model.preprocess import preprocess


@pytest.fixture
def trained(tiny_cfg, make_batch, tmp_path):
    """A tiny model after one optimizer step (so no weight is at its init), saved as a checkpoint."""
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = PaperMPI(cfg)
    opt = model.configure_optimizer(lr=1e-2)
    model(make_batch(cfg))["loss"].backward()
    opt.step()
    path = save_checkpoint(tmp_path / "ckpt.pt", model.eval(), iter_num=1)
    return model, path


def test_checkpoint_is_weights_only_loadable_without_frozen_text(trained):
    model, path = trained
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["iter_num"] == 1 and ckpt["model_config"] == model.cfg.model_dump(mode="json")
    assert not any(k.startswith("encoder.text.model.") for k in ckpt["model"])
    assert "encoder.text.proj.weight" in ckpt["model"]
    full = checkpoint_dict(model, include_frozen_text=True)
    assert any(k.startswith("encoder.text.model.") for k in full["model"])


def test_load_encoder_round_trip_matches_live_model(trained, make_batch):
    model, path = trained
    encoder = load_encoder(path)
    assert not encoder.training and encoder.text is None
    assert not any(p.requires_grad for p in encoder.parameters())
    images = make_batch(model.cfg)["inputs"][:, 0]
    agg, tokens = encoder.encode(images, prepared=True)
    live_agg, live_tokens = model.encoder.encode(images, prepared=True)
    assert agg.shape == (4, model.cfg.encoder_width) and tokens.shape == (4, model.cfg.num_patches, 64)
    torch.testing.assert_close(agg, live_agg)
    torch.testing.assert_close(tokens, live_tokens)
    # prepared images take exactly the training path, with the frame duplicated in slot 0
    frames = preprocess(torch.stack([images, images], 1))
    train_tokens, train_agg = model.encoder.encode_frames(frames, torch.zeros(4, 2, dtype=torch.long))
    torch.testing.assert_close(agg, train_agg)


def test_load_encoder_with_text_and_full_model_resume(trained, make_batch):
    model, path = trained
    encoder = load_encoder(path, with_text=True)
    images = make_batch(model.cfg)["inputs"][:, 0]
    agg, tokens = encoder.encode(images, text=["opens the drawer"] * 4)
    live_agg, live_tokens = model.encoder.encode(images, text=["opens the drawer"] * 4)
    assert agg.shape == (4, 2 * 64) and tokens.shape == (4, model.cfg.num_patches + model.cfg.text_max_len, 64)
    torch.testing.assert_close(agg, live_agg)
    torch.testing.assert_close(tokens, live_tokens)
    resumed = load_model(path).eval()
    batch = make_batch(model.cfg, seed=3)
    torch.testing.assert_close(resumed(batch)["loss"], model(batch)["loss"])


def test_text_without_text_branch_names_the_fix(trained):
    _, path = trained
    with pytest.raises(ValueError, match="with_text=True"):
        load_encoder(path).encode(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), text=["x"])


def test_hwc_chw_numpy_and_float_inputs_give_the_same_features(trained):
    model, path = trained
    encoder = load_encoder(path)
    chw = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    agg, tokens = encoder.encode(chw, prepared=True)
    for images in (chw.permute(0, 2, 3, 1).contiguous(), chw.permute(0, 2, 3, 1), chw.float() / 255,
                   chw.permute(0, 2, 3, 1).numpy()):
        other_agg, other_tokens = encoder.encode(images, prepared=True)
        torch.testing.assert_close(other_agg, agg)
        torch.testing.assert_close(other_tokens, tokens)
    # unprepared images are resized and centre-cropped the same way whatever their layout
    resized = encoder.encode(chw)
    for images in (chw.numpy(), chw.permute(0, 2, 3, 1).numpy(), list(chw)):
        torch.testing.assert_close(encoder.encode(images), resized)


def test_any_size_is_resized_and_centre_cropped(trained):
    _, path = trained
    encoder = load_encoder(path)
    wide = torch.randint(0, 256, (2, 96, 160, 3), dtype=torch.uint8)      # resized to 73 x 121, cropped 64 x 64
    agg, tokens = encoder.encode(wide)
    assert agg.shape == (2, 64) and tokens.shape == (2, 16, 64)
    one_agg, _ = encoder.encode(wide[1].numpy())                         # one image alone: the same features
    torch.testing.assert_close(one_agg[0], agg[1])


def test_dual_frame_encoder_returns_both_frames_tokens(tiny_cfg, tmp_path):
    model = PaperMPI(tiny_cfg(causality="dual-frame", language=False))
    encoder = load_encoder(save_checkpoint(tmp_path / "dual.pt", model))
    agg, tokens = encoder.encode(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    assert agg.shape == (2, 64) and tokens.shape == (2, 32, 64)


def test_preprocess_normalises_and_rejects_bad_input():
    white = preprocess(torch.full((1, 3, 8, 8), 255, dtype=torch.uint8))
    expected = (1 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(white[0, :, 0, 0], expected)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        preprocess(torch.randn(1, 3, 8, 8))
    with pytest.raises(ValueError, match="crop"):
        preprocess(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), image_size=16)
    with pytest.raises(ValueError, match="RGB"):
        preprocess(torch.zeros(1, 1, 8, 8, dtype=torch.uint8))


def test_mismatched_checkpoint_is_rejected(trained, tiny_cfg, tmp_path):
    _, path = trained
    ckpt = torch.load(path, weights_only=True)
    del ckpt["model"]["encoder.vit.slot_embed"]
    torch.save(ckpt, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="missing"):
        load_encoder(tmp_path / "broken.pt")
    torch.save({"weights": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an MPI checkpoint"):
        load_encoder(tmp_path / "other.pt")
