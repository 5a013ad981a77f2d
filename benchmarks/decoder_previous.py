"""A frozen copy of the decoder's scoring before the split first layer (commit a455027), for
benchmarks/train_speed.py to time side by side with today's: `log_likelihood` built the full
policy input of every (step, agent, candidate goal) row, [c, N, K, D+2] per chunk of 65 536
rows, and ran the MLP on it through nn.Sequential and torch.distributions.

Not used by lga itself.
"""

from __future__ import annotations

import torch

from lga.env.policy_inputs import all_goal_inputs
from lga.models import GaussianPolicy

CHUNK = 65536


def _log_prob(model: GaussianPolicy, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    out = model.net(x)
    mu = out[..., :2]
    std = torch.nn.functional.softplus(out[..., 2:4]) + model.config.min_std
    tril = torch.diag_embed(std)
    std = torch.diagonal(tril, dim1=-2, dim2=-1)
    return torch.distributions.Normal(mu, std).log_prob(action).sum(-1)


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, obs: torch.Tensor, goals: torch.Tensor,
                   actions: torch.Tensor) -> torch.Tensor:
    """log N(a_i^t; mu_ik^t, Sigma_ik^t): obs [T, N, D], goals [T, K, 2], actions [T, N, 2]
    -> [T, N, K] (diagonal covariance).
    """
    t, n, _ = obs.shape
    k = goals.shape[1]
    steps = max(1, CHUNK // (n * k))
    parts = []
    for s in range(0, t, steps):
        x = all_goal_inputs(obs[s:s + steps], goals[s:s + steps])  # [c, N, K, D+2]
        a = actions[s:s + steps, :, None, :].expand(*x.shape[:-1], 2)
        parts.append(_log_prob(model, x, a))  # [c, N, K]
    return torch.cat(parts)
