"""Hard EM (after Le et al. 2017, coordinated multi-agent imitation learning).

Per time step, the maximum-likelihood one-goal-per-agent assignment under the current decoder
(scipy's linear_sum_assignment), then a fit on the chosen (agent, goal) pairs; alternate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.config import TrainConfig
from lga.data import Demonstrations
from lga.methods.base import Assignment, Loss, TrainingData, log_likelihood, uniform_weights
from lga.models import GaussianPolicy


def hard_assignment(log_lik: torch.Tensor) -> torch.Tensor:
    """argmax over injective maps of sum_i log_lik[t, i, sigma(i)], per step  [T, N, K] one-hot."""
    t, n, k = log_lik.shape
    cost = -log_lik.double().cpu().numpy()
    cols = np.empty((t, n), dtype=np.int64)
    for s in range(t):
        rows, c = linear_sum_assignment(cost[s])
        cols[s, rows] = c
    return torch.nn.functional.one_hot(torch.from_numpy(cols), k).to(log_lik)


class HardEM:
    loss: Loss = "nll"

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> HardEM:
        return cls()

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        if iteration == 0:
            return Assignment(uniform_weights(data))  # as lga: no argmax of an untrained decoder
        log_lik = log_likelihood(model, data)
        weights = hard_assignment(log_lik)
        return Assignment(weights, float((weights * log_lik).sum()))

    def state_dict(self) -> dict[str, Any]:
        return {}  # each E-step depends only on the current decoder

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass
