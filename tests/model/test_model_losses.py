import math

import pytest
import torch
import torch.nn.functional as F

from mpi_data.model.losses import (
    box_cxcywh_to_xyxy,
    box_xyxy_to_cxcywh,
    detection_loss,
    generalized_box_iou,
    info_nce,
    patch_mse,
    patchify,
    unpatchify,
)


def giou_xyxy(a, b):
    return generalized_box_iou(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64),
                               fmt="xyxy").item()


@pytest.mark.parametrize(
    "a, b, expected",
    [
        ([0, 0, 1, 1], [0, 0, 1, 1], 1.0),                               # identical
        ([0, 0, 1, 1], [2, 0, 3, 1], 0 - (3 - 2) / 3),                   # disjoint, one box apart: -1/3
        ([0, 0, 1, 1], [1, 0, 2, 1], 0.0),                               # touching edges: IoU 0, hull = union
        ([0, 0, 2, 2], [0.5, 0.5, 1.5, 1.5], 1 / 4),                     # nested: hull = outer box
        ([0, 0, 2, 2], [1, 1, 3, 3], 1 / 7 - (9 - 7) / 9),               # partial overlap
        ([0, 0, 1, 1], [1, 1, 2, 2], 0 - (4 - 2) / 4),                   # touching corners: -1/2
    ],
)
def test_giou_hand_computed(a, b, expected):
    assert giou_xyxy(a, b) == pytest.approx(expected, abs=1e-6)
    assert giou_xyxy(b, a) == pytest.approx(expected, abs=1e-6)


def test_giou_far_apart_tends_to_minus_one_and_stays_in_range():
    assert giou_xyxy([0, 0, 0.01, 0.01], [10, 10, 10.01, 10.01]) == pytest.approx(-1.0, abs=1e-4)
    g = torch.Generator().manual_seed(0)
    a = box_cxcywh_to_xyxy(torch.rand(1000, 4, generator=g))
    b = box_cxcywh_to_xyxy(torch.rand(1000, 4, generator=g))
    giou = generalized_box_iou(a, b, fmt="xyxy")
    assert giou.min() >= -1 and giou.max() <= 1


def test_giou_cxcywh_matches_xyxy():
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(50, 4, generator=g), torch.rand(50, 4, generator=g)
    torch.testing.assert_close(generalized_box_iou(a, b), generalized_box_iou(box_cxcywh_to_xyxy(a),
                                                                               box_cxcywh_to_xyxy(b), fmt="xyxy"))
    torch.testing.assert_close(box_xyxy_to_cxcywh(box_cxcywh_to_xyxy(a)), a)
    with pytest.raises(ValueError, match="box format"):
        generalized_box_iou(a, b, fmt="xywh")


def test_detection_loss_is_l1_plus_one_minus_giou_over_all_predictions():
    target = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.3, 0.6, 0.1, 0.4]])
    assert detection_loss(target[None].repeat(3, 1, 1), target).item() == pytest.approx(0.0, abs=1e-6)
    pred = torch.rand(3, 2, 4)
    expected = sum((pred[k] - target).abs().mean() + (1 - generalized_box_iou(pred[k], target)).mean()
                   for k in range(3)) / 3
    assert detection_loss(pred, target).item() == pytest.approx(expected.item(), rel=1e-5)


def test_info_nce_matches_loop():
    g = torch.Generator().manual_seed(0)
    v, l = torch.randn(5, 8, generator=g), torch.randn(5, 8, generator=g)
    log_scale = torch.tensor(math.log(1 / 0.07))
    scale = 1 / 0.07
    total = 0.0
    for i in range(5):
        sims_v = [scale * F.cosine_similarity(v[i], l[j], dim=0) for j in range(5)]
        sims_l = [scale * F.cosine_similarity(l[i], v[j], dim=0) for j in range(5)]
        loss_v = -sims_v[i] + torch.logsumexp(torch.stack(sims_v), 0)
        loss_l = -sims_l[i] + torch.logsumexp(torch.stack(sims_l), 0)
        total += (loss_v + loss_l) / 2
    assert info_nce(v, l, log_scale).item() == pytest.approx(total.item() / 5, rel=1e-5)


def test_info_nce_clamps_scale_at_100_and_is_small_for_matched_pairs():
    v = torch.eye(4)
    big = info_nce(v, v, torch.tensor(10.0))
    assert big.item() == pytest.approx(info_nce(v, v, torch.tensor(math.log(100.0))).item())
    assert big.item() < 1e-3


def test_patch_mse_matches_direct_computation():
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 32, 32, generator=g)
    target = patchify(images, 16)
    pred = torch.randn(2, 4, 768, generator=g)
    total = 0.0
    for b in range(2):
        for n in range(4):
            t = target[b, n]
            mean, var = t.mean(), ((t - t.mean()) ** 2).sum() / (t.numel() - 1)
            total += (((t - mean) / (var + 1e-6).sqrt() - pred[b, n]) ** 2).mean()
    assert patch_mse(pred, target).item() == pytest.approx(total.item() / 8, rel=1e-5)


def test_patchify_layout_and_round_trip():
    images = torch.arange(2 * 3 * 32 * 32, dtype=torch.float32).view(2, 3, 32, 32)
    patches = patchify(images, 16)
    assert patches.shape == (2, 4, 16 * 16 * 3)
    # patch 1 is the top-right patch; its first pixel values are (r, g, b) of pixel (0, 16)
    torch.testing.assert_close(patches[0, 1, :3], images[0, :, 0, 16])
    torch.testing.assert_close(unpatchify(patches, 16), images)
