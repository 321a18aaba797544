"""Shape, behaviour and init checks of each component on tiny configs."""

import pytest
import torch

from mpi_data.model.aggregator import TokenAggregator
from mpi_data.model.causality import (
    DeformableAttention,
    DeformableFusion,
    DualFrame,
    build_fusion,
    deformable_attention,
    patch_centres,
)
from mpi_data.model.decoders import MLPDecoder, PredictionTransformer
from mpi_data.model.encoder import VisionTransformer
from mpi_data.model.layers import Attention, Skip, sincos_2d_position_embedding


@pytest.fixture
def cfg(tiny_cfg):
    return tiny_cfg()


def test_attention_fused_matches_explicit_path_with_mask():
    torch.manual_seed(0)
    attn = Attention(16, 4)
    x, context = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    mask = torch.tensor([[1] * 7, [1, 1, 1, 0, 0, 0, 0]])
    fused = attn(x, context, mask)
    attn.fused_attn = False
    torch.testing.assert_close(attn(x, context, mask), fused, atol=1e-5, rtol=1e-5)
    # padding is ignored: changing padded context tokens changes nothing
    context2 = context.clone()
    context2[1, 3:] = 100.0
    torch.testing.assert_close(attn(x, context2, mask)[1], fused[1], atol=1e-5, rtol=1e-5)


def test_sincos_position_embedding():
    pe = sincos_2d_position_embedding(64, 14)
    assert pe.shape == (196, 64)
    assert torch.unique(pe, dim=0).shape[0] == 196
    # first half encodes the column: patches in the same column share it
    torch.testing.assert_close(pe[0, :32], pe[14, :32])
    torch.testing.assert_close(pe[0, 32:], pe[1, 32:])


def test_vit_shapes_slots_and_joint_encoding(cfg):
    vit = VisionTransformer(cfg)
    frames = torch.randn(3, 2, 3, 64, 64)
    slots = torch.tensor([[0, 1], [0, 2], [0, 1]])
    tokens = vit(frames, slots)
    assert tokens.shape == (3, 2, cfg.num_patches, cfg.encoder_width)
    assert torch.isfinite(tokens).all()
    assert "pos_embed" not in vit.state_dict()                 # fixed, rebuilt from the config
    assert vit.slot_embed.shape == (3, cfg.encoder_width)
    # the slot embedding matters, and the frames are encoded jointly (frame 1 changes frame 0's tokens)
    other_slot = vit(frames, torch.tensor([[0, 2], [0, 2], [0, 1]]))
    assert not torch.allclose(other_slot[0], tokens[0]) and torch.allclose(other_slot[2], tokens[2], atol=1e-6)
    frames2 = frames.clone()
    frames2[:, 1] = torch.randn(3, 3, 64, 64)
    assert not torch.allclose(vit(frames2, slots)[:, 0], tokens[:, 0])


def test_vit_224_has_196_patches(tiny_cfg):
    cfg = tiny_cfg(image_size=224)
    tokens = VisionTransformer(cfg)(torch.randn(1, 2, 3, 224, 224), torch.tensor([[0, 1]]))
    assert tokens.shape == (1, 2, 196, cfg.encoder_width)


def test_deformable_core_matches_transformers_kernel():
    from transformers.models.deformable_detr.modeling_deformable_detr import MultiScaleDeformableAttention

    torch.manual_seed(0)
    B, h, w, H, Dh, Q, P = 2, 5, 7, 3, 4, 11, 4
    value = torch.randn(B, h * w, H, Dh)
    locations = torch.rand(B, Q, H, P, 2) * 1.2 - 0.1             # some points fall outside the grid
    weights = torch.rand(B, Q, H, P).softmax(-1)
    ours = deformable_attention(value, (h, w), locations, weights)
    theirs = MultiScaleDeformableAttention()(value, torch.tensor([[h, w]]), [(h, w)], torch.tensor([0]),
                                             locations[:, :, :, None], weights[:, :, :, None], 64)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("randomise", [False, True])
def test_deformable_module_matches_transformers_module(randomise):
    """The whole module (projections, per-head softmax, offsets, sampling) equals Deformable DETR's, same weights."""
    from transformers import DeformableDetrConfig
    from transformers.models.deformable_detr.modeling_deformable_detr import (
        DeformableDetrMultiscaleDeformableAttention,
    )

    torch.manual_seed(0)
    dim, H, P, g, B = 32, 4, 3, 5, 2
    ours = DeformableAttention(dim, H, P, g)
    if randomise:                                                   # the init is uniform; trained weights are not
        with torch.no_grad():
            for param in ours.parameters():
                param.normal_(0.0, 0.5)
    theirs = DeformableDetrMultiscaleDeformableAttention(
        DeformableDetrConfig(d_model=dim, num_feature_levels=1), num_heads=H, n_points=P
    )
    theirs.load_state_dict(ours.state_dict())
    query, source = torch.randn(B, g * g, dim), torch.randn(B, g * g, dim)
    reference = patch_centres(g)[None, :, None, :].expand(B, -1, 1, -1)   # [B, Q, levels, 2]
    expected, weights = theirs(
        query, encoder_hidden_states=source, reference_points=reference, spatial_shapes=torch.tensor([[g, g]]),
        spatial_shapes_list=[(g, g)], level_start_index=torch.tensor([0]),
    )
    torch.testing.assert_close(weights.sum(-1).sum(-1), torch.ones(B, g * g, H))   # each head sums to 1
    torch.testing.assert_close(ours(query, source), expected, atol=1e-5, rtol=1e-5)


def test_deformable_sampling_at_patch_centre_reads_that_patch():
    value = torch.randn(1, 9, 1, 2)
    centres = patch_centres(3)                                      # (x, y) in raster order
    out = deformable_attention(value, (3, 3), centres[None, :, None, None, :], torch.ones(1, 9, 1, 1))
    torch.testing.assert_close(out[0], value[0, :, 0])


def test_deformable_fusion_shape_init_and_params(cfg):
    fusion = build_fusion(cfg)
    assert isinstance(fusion, DeformableFusion)
    attn = fusion.attn
    assert attn.num_heads == cfg.encoder_heads and attn.num_points == 4
    assert torch.all(attn.sampling_offsets.weight == 0) and torch.all(attn.attention_weights.weight == 0)
    # head k's first point is one patch away in direction 2*pi*k/H, its p-th point p patches away
    offsets = attn.sampling_offsets.bias.view(cfg.encoder_heads, 4, 2)
    torch.testing.assert_close(offsets[0], torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]]))
    v0, v1 = torch.randn(2, cfg.num_patches, cfg.encoder_width), torch.randn(2, cfg.num_patches, cfg.encoder_width)
    out = fusion(v0, v1)
    assert out.shape == v0.shape and torch.isfinite(out).all()
    assert not torch.allclose(fusion(v0, torch.randn_like(v1)), out)


def test_dual_frame_concatenates_and_has_no_parameters(tiny_cfg):
    fusion = build_fusion(tiny_cfg(causality="dual-frame"))
    assert isinstance(fusion, DualFrame) and not list(fusion.parameters())
    v0, v1 = torch.randn(2, 16, 8), torch.randn(2, 16, 8)
    torch.testing.assert_close(fusion(v0, v1), torch.cat([v0, v1], 1))


def test_deformable_attention_rejects_indivisible_width():
    with pytest.raises(ValueError, match="divisible"):
        DeformableAttention(10, 3, 4, 14)


def test_aggregator_shared_weights_separate_latents_and_mask(cfg):
    agg = TokenAggregator(cfg)
    assert set(agg.latents) == {"vision", "language"}
    tokens = torch.randn(2, 9, cfg.encoder_width)
    vision, language = agg(tokens, "vision"), agg(tokens, "language")
    assert vision.shape == (2, cfg.encoder_width) and not torch.allclose(vision, language)
    mask = torch.tensor([[1] * 9, [1] * 4 + [0] * 5])
    pooled = agg(tokens, "language", mask)
    tokens2 = tokens.clone()
    tokens2[1, 4:] = 50.0
    torch.testing.assert_close(agg(tokens2, "language", mask), pooled, atol=1e-5, rtol=1e-5)
    assert TokenAggregator(cfg, ("vision",)).latents.keys() == {"vision"}


@pytest.mark.parametrize("decoder", ["prediction", "detection", "both"])
@pytest.mark.parametrize("language", [True, False])
def test_prediction_transformer_shapes(tiny_cfg, decoder, language):
    cfg = tiny_cfg(decoder=decoder, language=language)
    dec = PredictionTransformer(cfg)
    B, d = 2, cfg.encoder_width
    lang = torch.randn(B, 6, d) if language else None
    mask = torch.ones(B, 6, dtype=torch.long) if language else None
    q, dets = dec(torch.randn(B, 16, d), torch.randn(B, d), torch.randn(B, d), lang, mask)
    assert q.shape == (B, cfg.num_patches, cfg.decoder_width) and torch.isfinite(q).all()
    assert len(dets) == (cfg.decoder_depth if cfg.has_detection else 0)
    assert all(det.shape == (B, cfg.decoder_width) for det in dets)
    layer = dec.layers[0]
    assert isinstance(layer.lang_attn, Skip) != language
    assert isinstance(layer.det_attn, Skip) != cfg.has_detection


def test_prediction_transformer_queries_use_language_and_detection(tiny_cfg):
    cfg = tiny_cfg()
    dec = PredictionTransformer(cfg)
    B, d = 2, cfg.encoder_width
    vis, slot, agg, lang = torch.randn(B, 16, d), torch.randn(B, d), torch.randn(B, d), torch.randn(B, 5, d)
    mask = torch.ones(B, 5, dtype=torch.long)
    q, dets = dec(vis, slot, agg, lang, mask)
    q_lang, _ = dec(vis, slot, agg, torch.randn(B, 5, d), mask)
    q_agg, _ = dec(vis, slot, torch.randn(B, d), lang, mask)
    q_slot, _ = dec(vis, torch.randn(B, d), agg, lang, mask)
    assert not torch.allclose(q, q_lang) and not torch.allclose(q, q_agg) and not torch.allclose(q, q_slot)


def test_mlp_decoder_shapes(tiny_cfg):
    for causality, tokens in (("deformable", 16), ("dual-frame", 32)):
        cfg = tiny_cfg(decoder="none", causality=causality)
        out = MLPDecoder(cfg)(torch.randn(2, tokens, cfg.encoder_width), torch.randn(2, cfg.encoder_width))
        assert out.shape == (2, cfg.num_patches, 16 * 16 * 3)
