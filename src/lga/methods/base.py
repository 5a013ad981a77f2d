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

import torch

from lga.data import Demonstrations
from lga.env import policy_input
from lga.methods.candidates import nearest_goals
from lga.models import GaussianPolicy

CHUNK = 65536  # (step, agent, goal) rows per forward pass in an M-step's full objective
SCORE_ROWS = 8192  # (step, agent, candidate) rows per chunk of the E-step (benchmarks/train_speed.py)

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
    candidates: torch.Tensor | None = None  # [M, N, C] goals scored per (episode, agent); None: all

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, device: str | torch.device = "cpu",
                            candidates: int | None = None) -> TrainingData:
        """Build from the unlabelled view: the hidden assignment cannot reach a learner from here.

        `candidates` C < K keeps, per episode and agent, the C goals the agent comes nearest to
        (lga.methods.candidates); None or C >= K scores every goal."""
        d = demos.unlabeled()
        data = cls(obs=torch.from_numpy(d.observations).flatten(0, 1).to(device),
                   goals=torch.from_numpy(d.goals).flatten(0, 1).to(device),
                   actions=torch.from_numpy(d.actions).flatten(0, 1).to(device),
                   n_episodes=d.n_episodes, horizon=d.horizon)
        if candidates is not None and candidates < d.n_goals:
            data.candidates = nearest_goals(data.obs, data.goals, d.horizon, candidates)
        return data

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


    def step_candidates(self, start: int, stop: int) -> torch.Tensor | None:
        """The candidate goals of steps start..stop-1  [stop - start, N, C], or None (all)."""
        if self.candidates is None:
            return None
        episode = torch.arange(start, stop, device=self.device) // self.horizon
        return self.candidates[episode]


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
    """log N(a_i^t; mu_ik^t, Sigma_ik^t) for every step, agent and goal  [T, N, K].

    Streams over chunks of steps with the decoder's split first layer (no [.., N, K, D+2]
    input is built). With `data.candidates`, only those goals are scored; every other goal of
    an agent-step gets the lowest candidate's value there (lga.methods.candidates says why).
    """
    t, n, k = data.shape
    c = k if data.candidates is None else data.candidates.shape[-1]
    steps = max(1, SCORE_ROWS // (n * c))
    out = torch.empty(t, n, k, dtype=data.obs.dtype, device=data.device)
    for s in range(0, t, steps):
        e = min(s + steps, t)
        cand = data.step_candidates(s, e)  # [c, N, C] or None
        scores = model.score_goals(data.obs[s:e], data.goals[s:e], data.actions[s:e], cand)
        if cand is None:
            out[s:e] = scores
        else:
            out[s:e] = scores.amin(-1, keepdim=True)  # the floor of the goals left out
            out[s:e].scatter_(-1, cand, scores)
    return out


def uniform_log_prior(k: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """log theta of the uniform prior over K goal indices  [K]."""
    return torch.full((k,), -math.log(k), device=device)


def uniform_weights(data: TrainingData) -> torch.Tensor:
    """Every candidate goal weighted equally  [T, N, K] (all K, or the C candidates of each
    (episode, agent) with data.candidates)."""
    t, n, k = data.shape
    if data.candidates is None:
        return torch.full((t, n, k), 1.0 / k, device=data.device)
    c = data.candidates.shape[-1]
    weights = torch.zeros(data.n_episodes, n, k, device=data.device)
    weights.scatter_(-1, data.candidates, 1.0 / c)
    return weights.repeat_interleave(data.horizon, dim=0)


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
