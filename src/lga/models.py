"""The goal-conditioned Gaussian policy pi(a | o, g) = N(mu_phi(o, g), Sigma_phi(o, g))."""

from __future__ import annotations

import torch
from torch import nn
from torch.distributions import MultivariateNormal

from lga.config import ModelConfig
from lga.env import policy_input

ACT_DIM = 2


class GaussianPolicy(nn.Module):
    """MLP decoder f_phi: policy input [..., D+2] -> mean [..., 2] and Cholesky factor [..., 2, 2].

    The standard deviations are softplus(raw) + min_std, a floor that keeps the likelihood
    bounded: without it one (o, g) could claim a near-zero variance and dominate eq. (7).
    """

    def __init__(self, in_dim: int, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.in_dim = in_dim
        c = self.config
        n_out = ACT_DIM + ACT_DIM + (1 if c.covariance == "full" else 0)
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(c.layers):
            layers += [nn.Linear(width, c.hidden), nn.ReLU()]
            width = c.hidden
        layers.append(nn.Linear(width, n_out))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [..., D+2] -> (mu [..., 2], scale_tril [..., 2, 2])."""
        out = self.net(x)
        mu = out[..., :ACT_DIM]
        std = nn.functional.softplus(out[..., ACT_DIM:2 * ACT_DIM]) + self.config.min_std
        tril = torch.diag_embed(std)
        if self.config.covariance == "full":
            tril = tril.clone()
            tril[..., 1, 0] = out[..., 2 * ACT_DIM]
        return mu, tril

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log N(a; mu(x), Sigma(x)): x [..., D+2], action [..., 2] -> [...]."""
        mu, tril = self(x)
        if self.config.covariance == "diag":
            std = torch.diagonal(tril, dim1=-2, dim2=-1)
            return torch.distributions.Normal(mu, std).log_prob(action).sum(-1)
        return MultivariateNormal(mu, scale_tril=tril).log_prob(action)

    def mean_action(self, x: torch.Tensor) -> torch.Tensor:
        return self(x)[0]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The deterministic policy (mean action) in the rollout signature (obs, goal) -> action."""
        p = next(self.parameters())
        x = policy_input(obs.to(device=p.device, dtype=p.dtype), goal.to(device=p.device, dtype=p.dtype))
        return self.mean_action(x)
