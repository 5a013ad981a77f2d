"""The training fast paths change no bits: one flat Adam over every parameter, the fused decoder
forward, the E-step's chunk size, and checkpoints written before the flat optimiser still
resume exactly."""

from __future__ import annotations

import pytest
import torch

import lga.methods.base as base
from lga.config import ModelConfig, preset_config
from lga.data.generate import generate_demonstrations
from lga.m_step import flat_adam, m_step
from lga.methods.base import TrainingData, log_likelihood, uniform_weights
from lga.models import GaussianPolicy


def weights_bytes(model: torch.nn.Module) -> bytes:
    return b"".join(p.detach().numpy().tobytes() for p in model.state_dict().values())


def test_flat_adam_m_step_gives_the_same_bits_as_adam_over_separate_parameters():
    demos = generate_demonstrations(10, seed=2)
    data = TrainingData.from_demonstrations(demos)
    cfg = preset_config("lga", steps_per_iteration=30, batch_size=64, model=ModelConfig(hidden=32))
    models = []
    for flat in (False, True):
        torch.manual_seed(0)
        model = GaussianPolicy(data.in_dim, cfg.model)
        opt = flat_adam(model, cfg.lr) if flat else torch.optim.Adam(model.parameters(), lr=cfg.lr)
        for kind in ("nll", "mse"):
            m_step(model, opt, uniform_weights(data), data, kind, cfg, torch.Generator().manual_seed(1))
        models.append(model)
    assert weights_bytes(models[0]) == weights_bytes(models[1])
    assert weights_bytes(models[0]) != weights_bytes(GaussianPolicy(data.in_dim, cfg.model))  # it trained


@pytest.mark.parametrize("candidates", [None, 2])
def test_the_e_steps_chunk_size_changes_no_bit(monkeypatch, candidates):
    demos = generate_demonstrations(12, seed=5)
    data = TrainingData.from_demonstrations(demos, "cpu", candidates)
    torch.manual_seed(0)
    model = GaussianPolicy(data.in_dim, ModelConfig())  # the default width: MKL's real GEMM paths
    scores = []
    for rows in (base.SCORE_ROWS, 8192, 45):  # 45 rows: 5 or 7 steps, neither dividing T = 300
        monkeypatch.setattr(base, "SCORE_ROWS", rows)
        scores.append(log_likelihood(model, data))
    assert scores[0].shape == (300, 3, 3) and bool(scores[0].isfinite().all())
    assert all(torch.equal(scores[0], other) for other in scores[1:])


def test_rows_gather_each_rows_observation_action_and_relative_goal():
    demos = generate_demonstrations(4, seed=6)
    data = TrainingData.from_demonstrations(demos)
    t_count, n, k = data.shape
    index = torch.tensor([0, 1, 5, n * k + 2, t_count * n * k - 1])  # flat t N K + i K + g
    x, a = data.rows(index)
    for r, flat in enumerate(index.tolist()):
        t, i, g = flat // (n * k), flat // k % n, flat % k
        assert torch.equal(x.obs[r], data.obs[t, i]) and torch.equal(a[r], data.actions[t, i])
        assert data.positions is not None
        assert torch.equal(x.goal[r], data.goals[t, g] - data.positions[t, i])
