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
from lga.models import GaussianPolicy, Inputs

CHUNK = 65536  # (step, agent, goal) rows per forward pass when scoring the whole dataset
IMAGE_ROWS_PER_STEP = 64  # images are encoded once per (step, agent): ~1000 per pass

Loss = Literal["nll", "mse"]  # Gaussian negative log-likelihood (eq. 8), or behaviour cloning


@dataclass
class TrainingData:
    """Unlabelled demonstrations as flat tensors, T = M H steps.

    The decoder's input for a (step, agent, candidate goal) row is built when it is needed
    (`rows`), so memory stays linear in the data instead of holding [T, N, K, D+G].
    """

    obs: torch.Tensor  # [T, N, *obs_shape] float, or uint8 images
    goals: torch.Tensor  # [T, K, G]
    actions: torch.Tensor  # [T, N, A] float, or [T, N] long action indices
    n_episodes: int
    horizon: int
    positions: torch.Tensor | None = None  # [T, N, G]: the origin of the relative goal, if known
    features: torch.Tensor | None = None  # [T, N, F] beside the observation, if any
    mask: torch.Tensor | None = None  # [T] bool: real steps (None: every step is real)

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, device: str | torch.device = "cpu") -> TrainingData:
        """Build from the unlabelled view: the hidden assignment cannot reach a learner from here."""
        d = demos.unlabeled()

        def flat(arr: np.ndarray | None) -> torch.Tensor | None:
            if arr is None:
                return None
            return torch.from_numpy(np.ascontiguousarray(arr)).flatten(0, 1).to(device)

        obs, goals, actions = flat(d.step_observations()), flat(d.step_goals()), flat(d.actions)
        assert obs is not None and goals is not None and actions is not None
        if d.discrete:
            actions = actions.long()
        return cls(obs=obs, goals=goals, actions=actions, n_episodes=d.n_episodes, horizon=d.horizon,
                   positions=flat(d.step_positions()), features=flat(d.step_features()),
                   mask=flat(d.step_mask()))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, N, K)."""
        return self.obs.shape[0], self.obs.shape[1], self.goals.shape[1]

    @property
    def in_dim(self) -> int:
        """Width of the decoder's input for vector observations, D (+ F) + G."""
        width = int(np.prod(self.obs.shape[2:])) + self.goals.shape[-1]
        return width + (0 if self.features is None else self.features.shape[-1])

    @property
    def device(self) -> torch.device:
        return self.obs.device

    def goal_input(self, goals: torch.Tensor, positions: torch.Tensor | None) -> torch.Tensor:
        """The goal as the decoder sees it: relative to the agent where positions are known."""
        return goals if positions is None else goals - positions

    def rows(self, index: torch.Tensor) -> tuple[Inputs, torch.Tensor]:
        """Decoder inputs and actions of flat (step, agent, goal) row indices [R]."""
        _, n, k = self.shape
        t, i, g = index // (n * k), index // k % n, index % k
        pos = None if self.positions is None else self.positions[t, i]
        feats = None if self.features is None else self.features[t, i]
        return Inputs(self.obs[t, i], feats, self.goal_input(self.goals[t, g], pos)), self.actions[t, i]


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
    """log pi(a_i^t | o_i^t, g_k^t) for every step, agent and candidate goal  [T, N, K]; zero at
    padded steps, so they add nothing to an episode's evidence."""
    t, n, k = data.shape
    per_step = n * k if model.encoder is None else n * IMAGE_ROWS_PER_STEP
    steps = max(1, CHUNK // per_step)
    parts = []
    for s in range(0, t, steps):
        cut = slice(s, s + steps)
        goals = data.goals[cut].unsqueeze(1)  # [c, 1, K, G]
        pos = None if data.positions is None else data.positions[cut].unsqueeze(2)  # [c, N, 1, G]
        goal_in = data.goal_input(goals, pos).expand(goals.shape[0], n, k, goals.shape[-1])  # [c, N, K, G]
        feats = None if data.features is None else data.features[cut]
        parts.append(model.candidate_log_prob(data.obs[cut], feats, goal_in, data.actions[cut]))
    log_lik = torch.cat(parts)  # [T, N, K]
    if data.mask is not None:
        log_lik = log_lik * data.mask[:, None, None]
    return log_lik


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
