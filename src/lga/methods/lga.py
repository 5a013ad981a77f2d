"""Latent Goal Allocation by variational EM (Appendix B).

E-step, eq. (7): lambda_ik^t ∝ theta_k N(a_i^t; mu_ik^t, Sigma_ik^t), in log space.
M-step, eq. (8): the shared trainer fits the decoder on lambda-weighted pairs (lga.train.m_step).

Besides the paper's per-step mean field (`posterior="step"`, `one_goal_per_agent=False`), the
posterior can be tied over an episode (goals that do not move in an episode keep their
assignment, so the log-likelihoods of its H steps add up) and restricted to one goal per
agent (a posterior over injective agent -> goal maps: exact for small N, Sinkhorn otherwise).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import torch

from lga.config import Posterior, TrainConfig
from lga.data import Demonstrations
from lga.methods.base import (
    Assignment,
    Loss,
    TrainingData,
    log_likelihood,
    uniform_log_prior,
    uniform_weights,
)
from lga.models import GaussianPolicy

MAX_EXACT_MAPS = 5040  # injective maps enumerated exactly up to this many (N = K = 7)
SINKHORN_ITERS = 100


def injective_maps(n: int, k: int) -> torch.Tensor:
    """Every injective map from N agents to K goals  [P, N] with P = K! / (K - N)!."""
    return torch.tensor(list(itertools.permutations(range(k), n)), dtype=torch.long)


def independent_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent softmax over goals: log_joint [..., N, K] -> (lambda, log normaliser [...])."""
    log_z = torch.logsumexp(log_joint, dim=-1)  # [..., N]
    return torch.exp(log_joint - log_z.unsqueeze(-1)), log_z.sum(-1)


def assignment_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Marginals of p(sigma) ∝ exp(sum_i log_joint[i, sigma(i)]) over injective maps sigma.

    log_joint [B, N, K] -> (lambda [B, N, K], log normaliser [B]). Exact by enumeration when
    there are at most MAX_EXACT_MAPS maps; otherwise Sinkhorn's marginals (row sums one, column
    sums at most one) with the mean-field bound as the normaliser.
    """
    b, n, k = log_joint.shape
    if math.perm(k, n) <= MAX_EXACT_MAPS:
        maps = injective_maps(n, k).to(log_joint.device)  # [P, N]
        score = log_joint[:, torch.arange(n, device=log_joint.device), maps].sum(-1)  # [B, P]
        log_z = torch.logsumexp(score, dim=1)  # [B]
        p = torch.exp(score - log_z.unsqueeze(1))  # [B, P]
        onehot = torch.nn.functional.one_hot(maps, k).to(log_joint.dtype)  # [P, N, K]
        return torch.einsum("bp,pnk->bnk", p, onehot), log_z
    return sinkhorn_posterior(log_joint)


def sinkhorn_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Approximate marginals for large N: Sinkhorn on a K x K matrix padded with dummy agents.

    Rows sum to one exactly; after SINKHORN_ITERS iterations columns sum to one within ~1e-2.
    """
    b, n, k = log_joint.shape
    pad = torch.zeros(b, k - n, k, dtype=log_joint.dtype, device=log_joint.device)
    log_p = torch.cat([log_joint, pad], dim=1)  # [B, K, K]
    for _ in range(SINKHORN_ITERS):
        log_p = log_p - torch.logsumexp(log_p, dim=2, keepdim=True)
        log_p = log_p - torch.logsumexp(log_p, dim=1, keepdim=True)
    lam = torch.exp(log_p[:, :n])
    lam = lam / lam.sum(-1, keepdim=True)
    entropy = -(lam * torch.log(lam.clamp_min(1e-30))).sum((1, 2))
    return lam, (lam * log_joint).sum((1, 2)) + entropy


def e_step(log_lik: torch.Tensor, log_theta: torch.Tensor, horizon: int, posterior: Posterior,
           one_goal_per_agent: bool) -> tuple[torch.Tensor, float]:
    """Posterior lambda [T, N, K] from log_lik [T, N, K]; returns (lambda, log evidence).

    Computed in float64: summed over an episode, log-likelihoods reach magnitudes where float32
    normalisation leaves rows off one by more than 1e-5.
    """
    out_dtype = log_lik.dtype
    log_lik, log_theta = log_lik.double(), log_theta.double()
    t, n, k = log_lik.shape
    if posterior == "episode":
        # One z per (episode, agent): the H per-step likelihoods multiply, theta counts once.
        log_joint = log_lik.view(t // horizon, horizon, n, k).sum(1) + log_theta  # [M, N, K]
    else:
        log_joint = log_lik + log_theta  # E-step, eq. (7), in log space  [T, N, K]
    if one_goal_per_agent:
        lam, log_z = assignment_posterior(log_joint)
    else:
        lam, log_z = independent_posterior(log_joint)
    if posterior == "episode":
        lam = lam.repeat_interleave(horizon, dim=0)  # [T, N, K]
    return lam.to(out_dtype), float(log_z.sum())


class LatentGoalAllocation:
    """Variational EM over the latent goal index z_i^t (Section 3, Appendix B)."""

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.log_theta: torch.Tensor | None = None  # log prior over goal indices [K]

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> LatentGoalAllocation:
        return cls(cfg)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        if iteration == 0:
            # The untrained decoder's likelihoods are arbitrary, and an episode-tied posterior
            # would lock onto them: the first M-step fits every goal with equal weight instead.
            return Assignment(uniform_weights(data))
        lam, log_evidence = self.posterior(model, data)
        if self.cfg.update_prior:
            # M-step for the multinomial prior: theta_k = mean of lambda_k.
            self.log_theta = torch.log(lam.mean((0, 1)).clamp_min(1e-12))
        return Assignment(lam, log_evidence)

    def state_dict(self) -> dict[str, Any]:
        return {"log_theta": self.log_theta}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.log_theta = state["log_theta"]

    def posterior(self, model: GaussianPolicy, data: TrainingData) -> tuple[torch.Tensor, float]:
        """The E-step under the current decoder: lambda [T, N, K] and the log evidence."""
        _, _, k = data.shape
        log_theta = self.log_theta if self.log_theta is not None else uniform_log_prior(k, data.device)
        return e_step(log_likelihood(model, data), log_theta, data.horizon, self.cfg.posterior,
                      self.cfg.one_goal_per_agent)


def posterior_of(model: GaussianPolicy, demos: Demonstrations, cfg: TrainConfig) -> np.ndarray:
    """The E-step posterior lambda [M, H, N, K] of a trained decoder on any dataset.

    Uses the run's posterior settings with a uniform prior; labels are never read.
    """
    data = TrainingData.from_demonstrations(demos, next(model.parameters()).device)
    lam, _ = LatentGoalAllocation(cfg).posterior(model, data)
    return lam.view(data.n_episodes, data.horizon, *lam.shape[1:]).cpu().numpy()
