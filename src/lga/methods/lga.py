"""Latent Goal Allocation by variational EM (Appendix B).

E-step, eq. (7): lambda_ik^t ∝ theta_k N(a_i^t; mu_ik^t, Sigma_ik^t), in log space.
M-step, eq. (8): the shared trainer fits the decoder on lambda-weighted pairs (lga.m_step).

Besides the paper's per-step mean field (`posterior="step"`, `one_goal_per_agent=False`), the
posterior can be tied over an episode (goals that do not move in an episode keep their
assignment, so the log-likelihoods of its H steps add up), restricted to one goal per agent
(a posterior over injective agent -> goal maps: exact for small N, Sinkhorn otherwise;
lga.methods.posteriors), or a chain over the steps of an episode (`posterior="chain"`: the map
stays with probability 1 - eps and jumps otherwise, lga.methods.chain), with eps learned by EM
from the expected number of switches -- so goals may change within an episode, and on static
data eps falls toward 0, where the chain is the episode-tied posterior.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from lga.config import Posterior, TrainConfig
from lga.data.dataset import Demonstrations
from lga.methods.base import (
    Assignment,
    Loss,
    TrainingData,
    log_likelihood,
    uniform_log_prior,
    uniform_weights,
)
from lga.methods.chain import chain_posterior, switch_rate_m_step
from lga.methods.posteriors import (  # noqa: F401 - re-exported: lga's E-step primitives
    MAX_EXACT_MAPS,
    assignment_posterior,
    independent_posterior,
    injective_maps,
    sinkhorn_posterior,
)
from lga.models import GaussianPolicy


def e_step(log_lik: torch.Tensor, log_theta: torch.Tensor, horizon: int, posterior: Posterior,
           one_goal_per_agent: bool) -> tuple[torch.Tensor, float]:
    """Posterior lambda [T, N, K] from log_lik [T, N, K]; returns (lambda, log evidence).

    Computed in float64: summed over an episode, log-likelihoods reach magnitudes where float32
    normalisation leaves rows off one by more than 1e-5.

    Args:
        log_lik: [T, N, K] log pi(a_i^t | o_i^t, g_k^t), T = M H.
        log_theta: [K] log prior over goal indices.
        horizon: H, to group the T steps into episodes ("episode").
        posterior: "step" (eq. 7 at each step) or "episode" (tied over each episode).
        one_goal_per_agent: over injective agent -> goal maps instead of per agent.

    Returns:
        (lambda [T, N, K] in log_lik's dtype, each row summing to one; log evidence summed over
        steps or episodes, Sinkhorn's approximation where the maps are too many).

    Raises:
        ValueError: posterior "chain" (chain_e_step has its switch rate).
    """
    if posterior == "chain":
        raise ValueError("posterior='chain' needs a switch rate: use chain_e_step")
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


def chain_e_step(log_lik: torch.Tensor, horizon: int, eps: float) -> tuple[torch.Tensor, float, float]:
    """The chain posterior lambda [T, N, K] from log_lik [T, N, K] with switch rate eps; returns
    (lambda, log evidence, expected number of switches). Its prior over maps is the chain's own
    (uniform at each episode's first step), so there is no theta.

    Args:
        log_lik: [T, N, K] log pi, T = M H (the chain runs in float64 on the CPU).
        horizon: H.
        eps: the switch rate per step.

    Returns:
        (lambda [T, N, K] on log_lik's device and dtype; log evidence; expected switches over
        all M (H - 1) transitions, padded ones included).
    """
    t, n, k = log_lik.shape
    chain = chain_posterior(log_lik.cpu().view(t // horizon, horizon, n, k), eps, dtype=log_lik.dtype)
    lam = chain.lam.view(t, n, k).to(device=log_lik.device)
    return lam, chain.log_evidence, chain.expected_switches


def uniform_action_log_density(model: GaussianPolicy, data: TrainingData) -> float:
    """log u(a) of an action drawn uniformly over the actions' range: the box the data's
    continuous actions span (each side at least 2 min_std, so a dimension the data holds
    constant is as wide as the decoder's narrowest Gaussian), or 1 / n_actions.

    Args:
        model: the decoder (discrete or not, min_std).
        data: the data whose real steps' actions set the range.

    Returns:
        log u, a float.
    """
    if model.spec.discrete:
        return -math.log(model.spec.n_actions or 1)
    actions = data.actions.flatten(0, 1) if data.mask is None else data.actions[data.mask].flatten(0, 1)
    span = (actions.amax(0) - actions.amin(0)).double().clamp_min(2 * model.config.min_std)  # [A]
    return -float(span.log().sum())


def robust_log_likelihood(log_lik: torch.Tensor, log_u: float, rate: float,
                          mask: torch.Tensor | None = None) -> torch.Tensor:
    """log((1 - rate) pi(a | o, g) + rate u(a)) for log_lik = log pi  [T, N, K]: the E-step's
    emission with a share `rate` of off-model actions drawn with density u.

    One off-model step -- a collision the decoder has not learned -- then costs at most
    log(rate u) against any goal, instead of tens of nats against the true one, and no longer
    makes the chain jump for a step.

    Args:
        log_lik: [T, N, K] log pi(a_i^t | o_i^t, g_k^t) (log_likelihood).
        log_u: log u(a), uniform_action_log_density of the training data.
        rate: the share of off-model actions, in [0, 1); 0 returns log_lik unchanged.
        mask: [T] bool, the real steps (None: all); padded steps stay 0.

    Returns:
        [T, N, K], log_lik's dtype.
    """
    if rate == 0.0:
        return log_lik
    # in place on one new tensor, the off-model term a broadcast scalar (many agents: [T, N, K] is
    # 52 MB at N = K = 20, and three of them were the E-step's peak)
    robust = log_lik + math.log1p(-rate)
    torch.logaddexp(robust, torch.tensor(math.log(rate) + log_u, dtype=log_lik.dtype, device=log_lik.device),
                    out=robust)
    return robust if mask is None else robust.mul_(mask[:, None, None])


class LatentGoalAllocation:
    """Variational EM over the latent goal index z_i^t (Section 3, Appendix B)."""

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.eps = cfg.switch_rate  # the chain's switch rate per step

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> LatentGoalAllocation:
        """The registry's constructor (the data is not read)."""
        return cls(cfg)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The E-step (eq. 7) under the current decoder, then, for the chain, eps's M-step from
        the expected switches of real transitions (used from the next E-step on).

        Args:
            model: the current decoder.
            data: the unlabelled training data.
            iteration: the 0-based EM iteration; 0 gives uniform weights (no E-step).

        Returns:
            lambda [T, N, K] and the log evidence; for the chain, extras "switch_rate" (the eps
            used) and "switches" (expected switches of real transitions).
        """
        if iteration == 0:
            # The untrained decoder's likelihoods are arbitrary, and an episode-tied posterior
            # would lock onto them: the first M-step fits every goal with equal weight instead.
            return Assignment(uniform_weights(data))
        if self.cfg.posterior != "chain":
            lam, log_evidence = self.posterior(model, data)
            return Assignment(lam, log_evidence)
        used = self.eps
        real, padded = data.transitions()
        lam, log_evidence, switches = chain_e_step(self.log_lik(model, data), data.horizon, used)
        # A padded step's log-likelihood is 0, so the chain crosses ragged episodes' padding on
        # its prior alone: eps expected switches per padded transition, none of them data.
        switches = max(switches - used * padded, 0.0)
        if self.cfg.learn_switch_rate:
            # M-step for the switch rate: eps = expected switches / transitions.
            _, n, k = data.shape
            self.eps = switch_rate_m_step(switches, real, math.perm(k, n))
        return Assignment(lam, log_evidence, {"switch_rate": used, "switches": switches})

    def log_lik(self, model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
        """The E-step's emission log-likelihoods [T, N, K]: log pi, with cfg.outlier_rate's share
        of off-model actions (robust_log_likelihood).
        """
        log_lik = log_likelihood(model, data)
        if self.cfg.outlier_rate == 0.0:
            return log_lik
        log_u = uniform_action_log_density(model, data)
        return robust_log_likelihood(log_lik, log_u, self.cfg.outlier_rate, data.mask)

    def state_dict(self) -> dict[str, Any]:
        """What the next E-step uses beyond the decoder: {"eps": the switch rate}."""
        return {"eps": self.eps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the switch rate."""
        self.eps = float(state["eps"])

    def posterior(self, model: GaussianPolicy, data: TrainingData) -> tuple[torch.Tensor, float]:
        """The E-step under the current decoder and eps, without updating anything:
        (lambda [T, N, K], log evidence) under cfg.posterior with a uniform prior theta.
        """
        _, _, k = data.shape
        if self.cfg.posterior == "chain":
            lam, log_evidence, _ = chain_e_step(self.log_lik(model, data), data.horizon, self.eps)
            return lam, log_evidence
        return e_step(self.log_lik(model, data), uniform_log_prior(k, data.device), data.horizon,
                      self.cfg.posterior, self.cfg.one_goal_per_agent)
