"""The goal-conditioned Gaussian policy pi(a | o, g) = N(mu_phi(o, g), Sigma_phi(o, g)).

The decoder is a plain MLP on the policy input x = [o; g - p] (p: the agent's position inside o);
its state_dict is that of the `nn.Sequential` it has always been, so every model.pt loads. To
score every candidate goal of an agent-step, its first layer splits:

    W x + b = (W_o o - W_g p + b) + W_g g = W_obs o + b + W_g g,

an observation part computed once per agent-step and a goal part once per (step, goal), so the
E-step never builds the [..., N, K, D + 2] inputs and its first layer costs one addition per
candidate instead of D + 2 multiply-adds (`score_goals`).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.distributions import MultivariateNormal

from lga.config import ModelConfig
from lga.env import policy_input

ACT_DIM = 2
POS = slice(2, 4)  # the agent's own position inside an observation (lga.env.obs_position)
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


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

    # --- the MLP, with bias and ReLU fused ------------------------------------------------------

    def _linears(self) -> list[nn.Linear]:
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def head(self, pre: torch.Tensor) -> torch.Tensor:
        """The first layer's pre-activation [R, hidden] -> raw outputs [R, n_out]: ReLU, then the
        other layers, each one addmm (bias fused) and an in-place ReLU. `pre` is overwritten."""
        layers = self._linears()
        h = torch.relu_(pre)
        for layer in layers[1:-1]:
            h = torch.relu_(torch.addmm(layer.bias, h, layer.weight.t()))
        last = layers[-1]
        return torch.addmm(last.bias, h, last.weight.t())

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., D+2] -> raw outputs [..., n_out]: mean, pre-softplus std, (off-diagonal)."""
        first = self._linears()[0]
        flat = x.reshape(-1, x.shape[-1])
        out = self.head(torch.addmm(first.bias, flat, first.weight.t()))
        return out.view(*x.shape[:-1], out.shape[-1])

    def _std(self, out: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(out[..., ACT_DIM:2 * ACT_DIM]) + self.config.min_std

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [..., D+2] -> (mu [..., 2], scale_tril [..., 2, 2])."""
        out = self.raw(x)
        tril = torch.diag_embed(self._std(out))
        if self.config.covariance == "full":
            tril = tril.clone()
            tril[..., 1, 0] = out[..., 2 * ACT_DIM]
        return out[..., :ACT_DIM], tril

    def log_prob_raw(self, out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log N(a; mu, Sigma) from raw outputs [..., n_out] and actions [..., 2] -> [...].

        The diagonal case is torch.distributions.Normal's expression, term for term (so values
        and gradients are the same bits), without building the distribution object."""
        mu, std = out[..., :ACT_DIM], self._std(out)
        if self.config.covariance == "diag":
            var = std ** 2
            return (-((action - mu) ** 2) / (2 * var) - std.log() - LOG_SQRT_2PI).sum(-1)
        tril = torch.diag_embed(std).clone()
        tril[..., 1, 0] = out[..., 2 * ACT_DIM]
        return MultivariateNormal(mu, scale_tril=tril).log_prob(action)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log N(a; mu(x), Sigma(x)): x [..., D+2], action [..., 2] -> [...]."""
        return self.log_prob_raw(self.raw(x), action)

    def mean_action(self, x: torch.Tensor) -> torch.Tensor:
        return self.raw(x)[..., :ACT_DIM]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The deterministic policy (mean action) in the rollout signature (obs, goal) -> action."""
        p = next(self.parameters())
        x = policy_input(obs.to(device=p.device, dtype=p.dtype), goal.to(device=p.device, dtype=p.dtype))
        return self.mean_action(x)

    # --- the split first layer: every candidate goal of an agent-step -------------------------

    def split_first_layer(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(W_obs [hidden, D], W_goal [hidden, 2], b [hidden]) with W [o; g - p] + b =
        W_obs o + W_goal g + b, where W_obs is W's observation block less W_goal on p's columns."""
        first = self._linears()[0]
        d = self.in_dim - ACT_DIM
        w_goal = first.weight[:, d:]
        w_obs = first.weight[:, :d].clone()
        w_obs[:, POS] -= w_goal
        return w_obs, w_goal, first.bias

    @torch.no_grad()
    def score_goals(self, obs: torch.Tensor, goals: torch.Tensor, actions: torch.Tensor,
                    candidates: torch.Tensor | None = None) -> torch.Tensor:
        """log N(a_i; mu(o_i, g), Sigma(o_i, g)) of every agent's candidate goals at each step.

        obs [S, N, D], goals [S, K, 2], actions [S, N, 2]; candidates [S, N, C] goal indices
        (None: all K) -> [S, N, C] (or [S, N, K]). Equal to log_prob on the concatenated inputs
        up to float rounding; the first layer runs once per agent-step and once per goal.
        """
        s, n, d = obs.shape
        w_obs, w_goal, bias = self.split_first_layer()
        hidden = bias.shape[0]
        obs_part = torch.addmm(bias, obs.reshape(s * n, d), w_obs.t()).view(s, n, 1, hidden)
        goal_part = (goals.reshape(-1, ACT_DIM) @ w_goal.t()).view(s, -1, hidden)  # [S, K, hidden]
        if candidates is None:
            pre = goal_part[:, None].expand(s, n, *goal_part.shape[1:]) + obs_part  # [S, N, K, hidden]
        else:
            steps = torch.arange(s, device=obs.device)[:, None, None]
            pre = goal_part[steps, candidates] + obs_part  # [S, N, C, hidden]
        c = pre.shape[2]
        out = self.head(pre.view(-1, hidden)).view(s, n, c, -1)
        return self.log_prob_raw(out, actions[:, :, None, :].expand(s, n, c, ACT_DIM))
