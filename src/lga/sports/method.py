"""lga on tracking data: the chain over slot maps with an emission that also scores where each
player is, given his slot.

The paper's emission is log pi(a | o, g) (eq. 7). On football tracking at a few steps per
second the next displacement is mostly the velocity: the slot moves it by about 1 % of the
distance to the slot per half second, so the decoder alone tells slots apart by hundredths of
a nat per step, while where a player stands tells them apart by nats (what a per-frame Hungarian
step reads). `FormationLGA` scores both, as one generative model per agent-step,

    log p(x_i^t, a_i^t | g_k^t) = log N(x_i^t; g_k^t, diag(var_k)) + log pi(a_i^t | o_i^t, g_k^t),

so lga's E-step is a hidden Markov chain over injective player -> slot maps (lga.methods.chain)
whose emission is the formation's Gaussian and the learned dynamics: it adds the decoder and the
temporal chain (players carried through occlusions by the chain's prior, exchanges as its
switches) to what the Hungarian step reads. var_k is slot k's per-axis spread, re-estimated
after each E-step from lambda (its M-step); the first E-step scores positions only (the untrained
decoder's likelihoods are arbitrary). `positions_weight=0` is the paper's emission alone.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from lga.config import TrainConfig
from lga.methods.base import Assignment, TrainingData
from lga.methods.chain import chain_posterior
from lga.methods.lga import LatentGoalAllocation, chain_e_step
from lga.models import GaussianPolicy

MIN_VARIANCE = 1.0  # m^2: a slot's spread per axis is kept at least this wide


def position_log_likelihood(data: TrainingData, variance: torch.Tensor) -> torch.Tensor:
    """log N(x_i^t; g_k^t, diag(var_k)) for every step, agent and slot  [T, N, K] (float64),
    0 where the agent-step is not observed or padding.

    Args:
        data: positions [T, N, 2] and goals [T, K, 2] (and the masks).
        variance: [K, 2] per-slot variance per axis.

    Returns:
        [T, N, K] float64.
    """
    assert data.positions is not None, "FormationLGA needs positions"
    diff = data.positions.double()[:, :, None, :] - data.goals.double()[:, None, :, :]  # [T, N, K, 2]
    var = variance.double()[None, None]
    out = -0.5 * (diff ** 2 / var + torch.log(2 * math.pi * var)).sum(-1)
    if data.mask is not None:
        out = out * data.mask[:, None, None]
    if data.present is not None:
        out = out * data.present[:, :, None]
    return out


def slot_variance(data: TrainingData, lam: torch.Tensor) -> torch.Tensor:
    """The M-step of the slots' spread: sum lambda (x - g_k)^2 / sum lambda per slot and axis
    over observed agent-steps  [K, 2], at least MIN_VARIANCE.
    """
    assert data.positions is not None
    w = lam.double()
    if data.present is not None:
        w = w * data.present[:, :, None]
    if data.mask is not None:
        w = w * data.mask[:, None, None]
    diff2 = (data.positions.double()[:, :, None, :] - data.goals.double()[:, None, :, :]) ** 2  # [T, N, K, 2]
    num = (w[..., None] * diff2).sum((0, 1))  # [K, 2]
    den = w.sum((0, 1))[:, None]  # [K, 1]
    return (num / den.clamp_min(1e-9)).clamp_min(MIN_VARIANCE)


class FormationLGA(LatentGoalAllocation):
    """lga's chain E-step with the formation's positional emission beside the decoder's."""

    def __init__(self, cfg: TrainConfig, variance: torch.Tensor, positions_weight: float = 1.0,
                 horizon: int = 1) -> None:
        super().__init__(cfg, horizon, committing=False)  # the per-step share, as docs/real-match.md measured
        self.variance = variance.double().clone()  # [K, 2]
        self.positions_weight = positions_weight

    def extra_log_lik(self, data: TrainingData) -> torch.Tensor | None:
        """The positional term beside the decoder's emission  [T, N, K] (None at weight 0)."""
        if self.positions_weight == 0.0:
            return None
        return self.positions_weight * position_log_likelihood(data, self.variance)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The chain E-step (at iteration 0 on positions alone), then the slots' spread."""
        if iteration == 0:
            if self.positions_weight == 0.0:
                return super().assign(model, data, iteration)
            log_lik = self.positions_weight * position_log_likelihood(data, self.variance)
            lam, log_evidence, _ = chain_e_step(log_lik, data.horizon, self.eps)
            lam = lam.to(data.goals.dtype)
        else:
            out = super().assign(model, data, iteration)
            lam, log_evidence = out.weights, out.log_evidence
            if self.positions_weight == 0.0:
                return out
        self.variance = slot_variance(data, lam)
        return Assignment(lam, log_evidence, {"switch_rate": self.eps})

    def filtered(self, model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
        """The chain's prediction of each step's slots before its action  [T, N, K]: at step t
        the posterior given the actions before t and the positions up to t (never a_t, nor
        anything after t). One chain per prefix length: H chains over the episodes.
        """
        t, n, k = data.shape
        h = data.horizon
        full = self.log_lik(model, data).double().view(-1, h, n, k)  # [M, H, N, K]
        if self.positions_weight:
            here = (self.positions_weight * position_log_likelihood(data, self.variance)).view(-1, h, n, k)
        else:
            here = torch.zeros_like(full)
        out = torch.empty(full.shape, dtype=torch.float64)
        for step in range(h):
            prefix = torch.cat([full[:, :step], here[:, step:step + 1]], 1)  # [M, step + 1, N, K]
            out[:, step] = chain_posterior(prefix, self.eps).lam[:, step]
        return out.view(t, n, k)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "variance": self.variance}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.variance = state["variance"]
