"""Behaviour cloning: each head fits a known observation -> action map, the seed decides the policy, and the
proprio-conditioned MAP head computes what the official MPI evaluation's `PCAdaPolicy` computes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mpi_data.eval.bc import BCConfig, BCPolicy, ConvPolicy, Head, PCMapPolicy, train_bc

OFFICIAL_PCMAP = Path(__file__).parent / "data" / "official_pcmap" / "official_pcmap.safetensors"
MAP = Head("pcmap", width=16, heads=2, proprio=4)


def _pairs(n: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 6)).astype(np.float32) * [1, 10, 0.1, 1, 1, 100]  # unscaled: BatchNorm's job
    y = np.tanh(x[:, :4] / [1, 10, 0.1, 1]).astype(np.float32)
    return x, y


def test_the_head_learns_the_demonstrated_actions():
    x, y = _pairs()
    policy = train_bc(x, y, BCConfig(steps=600, hidden=64), seed=0)
    test_x, test_y = _pairs(64, seed=1)
    actions = policy.act(test_x)
    error = np.mean((actions - test_y) ** 2)
    assert error < 0.1 * test_y.var()
    assert not policy.training
    # an observation's action does not depend on the batch it comes in (the rollouts batch whatever still runs)
    np.testing.assert_allclose(policy.act(test_x[5:6])[0], actions[5], rtol=1e-5, atol=1e-6)


def test_same_seed_same_policy_other_seed_other_policy():
    x, y = _pairs(64)
    cfg = BCConfig(steps=20, hidden=16)
    a, b, c = (train_bc(x, y, cfg, seed=s) for s in (0, 0, 1))
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.net[-1].weight, c.net[-1].weight)


def test_the_architecture_follows_the_config():
    policy = BCPolicy(10, 4, BCConfig(hidden=32, layers=3))
    linears = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
    assert isinstance(policy.net[0], torch.nn.BatchNorm1d)
    assert [(m.in_features, m.out_features) for m in linears] == [(10, 32), (32, 32), (32, 32), (32, 4)]


def test_too_few_pairs_are_refused():
    with pytest.raises(ValueError, match="at least 2"):
        train_bc(np.zeros((1, 3), np.float32), np.zeros((1, 4), np.float32), BCConfig(), seed=0)


def _official_to_ours(state: dict) -> dict:
    """The official `PCAdaPolicy`'s parts (adapter.adapter = its MAPBlock, proprio_projector, model = FCNetwork)
    under our names."""
    names = [("adapter.adapter.latents", "latents"), ("adapter.adapter.", "map."),
             ("proprio_projector.layers.0.", "proprio.0."), ("proprio_projector.layers.1.", "proprio.2."),
             ("model.bn.", "head.0."), ("model.fc_layers.0.", "head.1."), ("model.out_shift", "action_mean"),
             ("model.out_scale", "action_std")]
    out = {}
    for key, value in state.items():
        old, new = next((o, n) for o, n in names if key.startswith(o))
        out[new + key[len(old):]] = value
    return out


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_pcmap_forward_is_the_official_pcadapolicy(mode):
    """Official weights and inputs (tests/eval/data/official_pcmap/README.md): our forward gives the official
    outputs within 1e-5, with BatchNorm on its running statistics (eval) and on the batch's (train)."""
    from safetensors.torch import load_file

    data = load_file(OFFICIAL_PCMAP)
    width, heads, proprio, actions, _, batch = data["config"].tolist()
    state = _official_to_ours({k[len("state."):]: v for k, v in data.items() if k.startswith("state.")})
    policy = PCMapPolicy(width, heads, proprio, actions, np.zeros(actions), np.ones(actions))
    policy.load_state_dict(state, strict=True)
    x = torch.cat([data["input.tokens"].flatten(1), data["input.proprio"]], dim=1)
    policy.train(mode == "train")
    with torch.no_grad():
        ours = policy(x)
    assert ours.shape == (batch, actions)
    torch.testing.assert_close(ours, data[f"output.{mode}"], rtol=0, atol=1e-5)
    assert (ours - data["output.eval" if mode == "train" else "output.train"]).abs().max() > 1e-3  # modes differ


def _sequences(n: int, seed: int, tokens: int = 6, width: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Token sequences whose action is the first 4 numbers of the token that the proprioception points at: token k
    carries a code of its place (as patch tokens carry their position), and the proprioception names one of the
    first four places. Only a query that reads the proprioception can find the token."""
    rng = np.random.default_rng(seed)
    seq = rng.normal(size=(n, tokens, width)).astype(np.float32)
    seq[:, :, width - tokens:] = 3 * np.eye(tokens, dtype=np.float32)  # the place code
    pick = rng.integers(0, 4, n)
    proprio = np.eye(4, dtype=np.float32)[pick] * 2
    actions = seq[np.arange(n), pick, :4]
    return np.concatenate([seq.reshape(n, -1), proprio], axis=1), actions


def test_pcmap_learns_to_read_the_token_its_proprioception_names():
    x, y = _sequences(2048, seed=0)
    policy = train_bc(x, y, BCConfig(steps=500), seed=0, head=MAP)
    assert isinstance(policy, PCMapPolicy) and not policy.training
    test_x, test_y = _sequences(256, seed=1)
    error = np.mean((policy.act(test_x) - test_y) ** 2)
    chance = np.mean((y.mean(axis=0) - test_y) ** 2)  # the mean action
    assert error < 0.1 * chance, (error, chance)  # 0.015 against 0.96 when written
    np.testing.assert_allclose(policy.act(test_x[3:4])[0], policy.act(test_x)[3], rtol=1e-4, atol=1e-5)


def test_pcmap_same_seed_same_policy_and_the_action_scale_is_the_demonstrations():
    x, y = _sequences(64, seed=0)
    y = y * [1, 2, 3, 0] + [0, 0, 0, 0.5]  # the last action never varies: its std is 0, its output the mean
    a, b, c = (train_bc(x, y.astype(np.float32), BCConfig(steps=10), seed=s, head=MAP) for s in (0, 0, 1))
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.latents, c.latents)
    np.testing.assert_allclose(a.action_std.numpy(), y.std(axis=0), rtol=1e-5)
    np.testing.assert_allclose(a.act(x)[:, 3], 0.5, rtol=1e-6)


def test_pcmap_refuses_rows_that_are_not_token_sequences():
    with pytest.raises(ValueError, match="not token sequences of width 16"):
        train_bc(np.zeros((4, 16 * 3 + 5), np.float32), np.zeros((4, 4), np.float32), BCConfig(), seed=0,
                 head=MAP)


def _squares(n: int, seed: int, size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Frames of a bright 6-pixel square at a random place on a noisy background, whose action is the square's
    centre (x, y in [-1, 1]) and two proprioception numbers; only the pixels say where the square is."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 60, (n, size, size, 3)).astype(np.float32)
    xy = rng.integers(4, size - 10, (n, 2))
    for f, (x, y) in zip(frames, xy):
        f[y:y + 6, x:x + 6] = 250
    proprio = rng.normal(size=(n, 4)).astype(np.float32)
    centre = (xy + 3) / size * 2 - 1
    actions = np.concatenate([centre, proprio[:, :2]], axis=1).astype(np.float32)
    return np.concatenate([frames.reshape(n, -1), proprio], axis=1), actions


def test_the_conv_baseline_learns_where_the_pixels_say():
    x, y = _squares(1024, seed=0)
    conv = Head("conv", width=32, proprio=4)
    policy = train_bc(x, y, BCConfig(steps=300, hidden=64), seed=0, head=conv)
    assert isinstance(policy, ConvPolicy) and not policy.training
    test_x, test_y = _squares(128, seed=1)
    error = np.mean((policy.act(test_x)[:, :2] - test_y[:, :2]) ** 2)
    chance = np.mean((y[:, :2].mean(axis=0) - test_y[:, :2]) ** 2)
    assert error < 0.2 * chance, (error, chance)


def test_random_shift_moves_the_frame_by_at_most_four_pixels_and_keeps_the_proprioception():
    policy = ConvPolicy(16, 4, 4, BCConfig(hidden=8))
    frame = np.zeros((16, 16, 3), np.float32)
    frame[8, 5] = 255  # one bright pixel
    x = torch.from_numpy(np.concatenate([np.tile(frame.reshape(1, -1), (64, 1)), np.ones((64, 4))], 1)).float()
    shifted = policy.shift(x, torch.Generator().manual_seed(0))
    assert torch.equal(shifted[:, -4:], x[:, -4:])
    moves = set()
    for row in shifted[:, :-4].reshape(64, 16, 16, 3)[..., 0]:
        (ys, xs) = torch.nonzero(row == 255, as_tuple=True)
        assert len(ys) == 1  # the pixel moved, not smeared (the replicated edge is black here)
        moves.add((int(ys[0]) - 8, int(xs[0]) - 5))
    assert all(abs(dy) <= 4 and abs(dx) <= 4 for dy, dx in moves) and len(moves) > 10
    again = policy.shift(x, torch.Generator().manual_seed(0))
    assert torch.equal(shifted, again)


def test_conv_refuses_rows_that_are_not_frames():
    with pytest.raises(ValueError, match="not a 16 x 16 RGB frame"):
        train_bc(np.zeros((4, 16 * 16 * 3), np.float32), np.zeros((4, 4), np.float32), BCConfig(), seed=0,
                 head=Head("conv", width=16, proprio=4))
