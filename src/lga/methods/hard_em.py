"""Hard EM (after Le et al. 2017, coordinated multi-agent imitation learning).

Per time step, the maximum-likelihood one-goal-per-agent assignment under the current decoder
(scipy's linear_sum_assignment), then a fit on the chosen (agent, goal) pairs; alternate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.config import TrainConfig
from lga.data import Demonstrations
from lga.methods.base import Assignment, Loss, TrainingData, log_likelihood, uniform_weights
from lga.methods.chain import chain_log_joint, chain_viterbi, switch_rate_m_step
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


class HardEMViterbi:
    """Hard EM with a temporal prior: the most probable path of one-goal-per-agent maps per
    episode under the chain's stay-or-jump prior (Viterbi, lga.methods.chain), the matching
    baseline of lga's chain posterior; Le et al. (2017) combine such an HMM with per-frame
    assignment. eps is refitted from the path's own switch count (hard EM)."""

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.eps = cfg.switch_rate

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> HardEMViterbi:
        return cls(cfg)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        if iteration == 0:
            return Assignment(uniform_weights(data))  # as lga: no path of an untrained decoder
        t, n, k = data.shape
        m, h = data.n_episodes, data.horizon
        log_lik = log_likelihood(model, data).double().cpu().view(m, h, n, k)  # [M, H, N, K]
        paths = chain_viterbi(log_lik, self.eps)  # [M, H, N]
        log_joint = float(chain_log_joint(log_lik, self.eps, paths).sum())
        # A ragged episode's padding (log-likelihood 0) never switches on the best path: staying
        # scores log(1 - eps) > log(eps / (P - 1)). So only its real transitions are counted.
        switches = float((paths[:, 1:] != paths[:, :-1]).any(-1).sum())
        used = self.eps
        if self.cfg.learn_switch_rate:
            self.eps = switch_rate_m_step(switches, data.transitions()[0], math.perm(k, n))
        weights = torch.nn.functional.one_hot(paths.reshape(t, n), k).to(data.goals)
        return Assignment(weights.to(data.device), log_joint, {"switch_rate": used, "switches": switches})

    def state_dict(self) -> dict[str, Any]:
        return {"eps": self.eps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.eps = float(state["eps"])
