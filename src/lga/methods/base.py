"""What every learning method shares: the unlabelled training data, the decoder's
log-likelihood of every candidate goal, and the method protocol.

A method only says which goal each (step, agent) pair is trained on, as weights over the K
candidate goals (`Assignment`); the trainer (lga.train) then fits the shared decoder on those
weighted pairs, the M-step of eq. (8).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import torch

from lga.data import Demonstrations
from lga.env import all_goal_inputs, policy_input
from lga.models import GaussianPolicy

CHUNK = 65536  # (step, agent, goal) rows per forward pass when scoring the whole dataset

Loss = Literal["nll", "mse"]  # Gaussian negative log-likelihood (eq. 8), or behaviour cloning


@dataclass
class TrainingData:
    """Unlabelled demonstrations as flat tensors, T = M H steps.

    The policy input of a (step, agent, candidate goal) row is built when it is needed
    (`inputs`), so memory stays linear in the data instead of holding [T, N, K, D+2].
    """

    obs: torch.Tensor  # [T, N, D]
    goals: torch.Tensor  # [T, K, 2]
    actions: torch.Tensor  # [T, N, 2]
    n_episodes: int
    horizon: int

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, device: str | torch.device = "cpu") -> TrainingData:
        """Build from the unlabelled view: the hidden assignment cannot reach a learner from here."""
        d = demos.unlabeled()
        return cls(obs=torch.from_numpy(np.ascontiguousarray(d.step_observations())).flatten(0, 1).to(device),
                   goals=torch.from_numpy(np.ascontiguousarray(d.step_goals())).flatten(0, 1).to(device),
                   actions=torch.from_numpy(d.actions).flatten(0, 1).to(device),
                   n_episodes=d.n_episodes, horizon=d.horizon)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, N, K)."""
        return self.obs.shape[0], self.obs.shape[1], self.goals.shape[1]

    @property
    def in_dim(self) -> int:
        """Width of the decoder's input, D + 2."""
        return self.obs.shape[-1] + self.goals.shape[-1]

    @property
    def device(self) -> torch.device:
        return self.obs.device

    def rows(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Policy inputs [R, D+2] and actions [R, 2] of flat (step, agent, goal) row indices [R]."""
        _, n, k = self.shape
        t, i, g = index // (n * k), index // k % n, index % k
        return policy_input(self.obs[t, i], self.goals[t, g]), self.actions[t, i]


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
    """log N(a_i^t; mu_ik^t, Sigma_ik^t) for every step, agent and candidate goal  [T, N, K]."""
    t, n, k = data.shape
    steps = max(1, CHUNK // (n * k))
    parts = []
    for s in range(0, t, steps):
        x = all_goal_inputs(data.obs[s:s + steps], data.goals[s:s + steps])  # [c, N, K, D+2]
        a = data.actions[s:s + steps, :, None, :].expand(*x.shape[:-1], 2)
        parts.append(model.log_prob(x, a))  # [c, N, K]
    return torch.cat(parts)


def uniform_log_prior(k: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """log theta of the uniform prior over K goal indices  [K]."""
    return torch.full((k,), -math.log(k), device=device)


def uniform_weights(data: TrainingData) -> torch.Tensor:
    """Every candidate goal weighted equally  [T, N, K]."""
    t, n, k = data.shape
    return torch.full((t, n, k), 1.0 / k, device=data.device)


@dataclass
class Assignment:
    """What a method trains on this iteration: weights over goals and, for EM, the evidence."""

    weights: torch.Tensor  # [T, N, K], rows sum to one
    log_evidence: float = math.nan  # the E-step's log p(a | o, G), or an ELBO where approximate
    extras: dict[str, float] = field(default_factory=dict)  # e.g. the switch rate used, for metrics


class Method(Protocol):
    """A learning method: which goal each (step, agent) is trained on, and with which loss."""

    loss: Loss

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment: ...

    def state_dict(self) -> dict[str, Any]: ...  # what a checkpoint must keep to resume exactly

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


# Called after each iteration with (iteration, weights [T, N, K]); returns extra metrics.
Monitor = Callable[[int, torch.Tensor], dict[str, float]]
