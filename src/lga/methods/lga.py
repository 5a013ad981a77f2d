"""Latent Goal Allocation by variational EM (Appendix B).

E-step, eq. (7): lambda_ik^t ∝ theta_k N(a_i^t; mu_ik^t, Sigma_ik^t), in log space.
M-step, eq. (8): the shared trainer fits the decoder on lambda-weighted pairs (lga.trainer.m_step).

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

import numpy as np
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
        data: the data whose real, observed agent-steps' actions set the range.

    Returns:
        log u, a float.
    """
    if model.spec.discrete:
        return -math.log(model.spec.n_actions or 1)
    keep = torch.ones(data.actions.shape[:2], dtype=torch.bool, device=data.device)  # [T, N]
    if data.mask is not None:
        keep &= data.mask[:, None]
    if data.present is not None:  # unobserved agent-steps hold placeholders, not actions
        keep &= data.present
    actions = data.actions[keep]  # [R, A]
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


SETTLED = 0.999  # rescore_every: an unchanged episode this sure of every step waits to be re-scored


class LatentGoalAllocation:
    """Variational EM over the latent goal index z_i^t (Section 3, Appendix B)."""

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.log_theta: torch.Tensor | None = None  # log prior over goal indices [K]
        self.eps = cfg.switch_rate  # the chain's switch rate per step
        # rescore_every > 1: each episode's argmax map when last scored, whether it has settled,
        # and its evidence and expected switches then
        self.argmax: torch.Tensor | None = None  # [M, H, N]
        self.settled: torch.Tensor | None = None  # [M] bool
        self.episode_evidence: torch.Tensor | None = None  # [M]
        self.episode_switches: torch.Tensor | None = None  # [M]

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> LatentGoalAllocation:
        """The registry's constructor.

        Args:
            cfg: the training configuration (posterior, one_goal_per_agent, update_prior,
                switch_rate, learn_switch_rate).
            demos: not read.

        Returns:
            The method: uniform prior, eps = cfg.switch_rate.
        """
        return cls(cfg)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The E-step (eq. 7) under the current decoder, then the method's own M-steps: eps from
        the expected switches of real transitions (chain, learn_switch_rate) or theta (update_prior),
        used from the next E-step on.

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
        if self.cfg.posterior == "chain":
            used = self.eps
            real, padded = data.transitions()
            if self.cfg.rescore_every > 1:
                lam, log_evidence, switches, rescored = self._lazy_chain_e_step(model, data, iteration)
            else:
                lam, log_evidence, switches = chain_e_step(self.log_lik(model, data), data.horizon, used)
                rescored = 1.0
            # A padded step's log-likelihood is 0, so the chain crosses ragged episodes' padding on
            # its prior alone: eps expected switches per padded transition, none of them data.
            switches = max(switches - used * padded, 0.0)
            if self.cfg.learn_switch_rate:
                # M-step for the switch rate: eps = expected switches / transitions.
                _, n, k = data.shape
                self.eps = switch_rate_m_step(switches, real, math.perm(k, n))
            extras = {"switch_rate": used, "switches": switches}
            if self.cfg.rescore_every > 1:
                extras["rescored"] = rescored
            return Assignment(lam, log_evidence, extras, complete=rescored == 1.0)
        lam, log_evidence = self.posterior(model, data)
        if self.cfg.update_prior:
            # M-step for the multinomial prior: theta_k = mean of lambda_k.
            self.log_theta = torch.log(lam.mean((0, 1)).clamp_min(1e-12))
        return Assignment(lam, log_evidence)

    def _lazy_chain_e_step(self, model: GaussianPolicy, data: TrainingData, iteration: int
                           ) -> tuple[torch.Tensor, float, float, float]:
        """The chain E-step that re-scores settled episodes only every cfg.rescore_every E-steps.

        An episode is settled when its argmax map is the one it had when last scored and every
        real step's largest lambda is at least SETTLED; until it is scored again it trains on
        that argmax (one-hot, within 1 - SETTLED of its lambda) and keeps its evidence and
        switch count. The first E-step and every rescore_every-th after it score every episode.

        Returns:
            (lambda [T, N, K], log evidence, expected switches, share of episodes scored).
        """
        t, n, k = data.shape
        m, h = data.n_episodes, data.horizon
        record = (self.argmax, self.settled, self.episode_evidence, self.episode_switches)
        full = record[0] is None or (iteration - 1) % self.cfg.rescore_every == 0
        index = torch.arange(m) if full or record[1] is None else torch.nonzero(~record[1]).squeeze(1)  # [E]
        sub = data if full else data.episodes(index.to(data.device))
        log_lik = self.log_lik(model, sub, data).cpu().view(len(index), h, n, k)  # [E, H, N, K]
        chain = chain_posterior(log_lik, self.eps)
        argmax = chain.lam.argmax(-1).to(torch.int16 if k < 2**15 else torch.int64)  # [E, H, N]
        confident = chain.lam.amax(-1)  # [E, H, N]
        if sub.mask is not None:  # padding follows the prior: it says nothing of settling
            confident = confident.masked_fill(~sub.mask.cpu().view(-1, h, 1), 1.0)
        last, settled, evidence, switches = record
        if last is None or settled is None or evidence is None or switches is None:  # the first E-step
            last, settled = argmax, torch.zeros(m, dtype=torch.bool)
            evidence, switches = chain.episode_evidence, chain.episode_switches
        else:
            same = (argmax == last[index]).flatten(1).all(1)  # [E]
            settled[index] = same & (confident.flatten(1).amin(1) >= SETTLED)
            last[index] = argmax
            evidence[index] = chain.episode_evidence
            switches[index] = chain.episode_switches
        self.argmax, self.settled = last, settled
        self.episode_evidence, self.episode_switches = evidence, switches
        if full:
            lam = chain.lam
        else:
            lam = torch.nn.functional.one_hot(last.long(), k).double()  # [M, H, N, K]
            lam[index] = chain.lam
        lam = lam.view(t, n, k).to(device=data.device, dtype=data.goals.dtype)
        return lam, float(evidence.sum()), float(switches.sum()), len(index) / m

    def log_lik(self, model: GaussianPolicy, data: TrainingData,
                whole: TrainingData | None = None) -> torch.Tensor:
        """The E-step's emission log-likelihoods [T, N, K]: log pi, with cfg.outlier_rate's share
        of off-model actions (robust_log_likelihood).

        Args:
            model: the decoder.
            data: the unlabelled data to score.
            whole: the data whose actions' range sets u when `data` is some of its episodes
                (the lazy E-step); None: `data` itself.

        Returns:
            [T, N, K] float.
        """
        log_lik = log_likelihood(model, data)
        if self.cfg.outlier_rate == 0.0:
            return log_lik
        log_u = uniform_action_log_density(model, whole if whole is not None else data)
        robust = robust_log_likelihood(log_lik, log_u, self.cfg.outlier_rate, data.mask)
        return robust if data.present is None else robust.mul_(data.present[:, :, None])

    def state_dict(self) -> dict[str, Any]:
        """What the next E-step uses beyond the decoder.

        Returns:
            {"log_theta": [K] tensor or None (uniform), "eps": float, and for rescore_every > 1
            the settled episodes' record: "argmax" [M, H, N], "settled" [M], "episode_evidence"
            and "episode_switches" [M] (None before the first E-step)}.
        """
        return {"log_theta": self.log_theta, "eps": self.eps, "argmax": self.argmax,
                "settled": self.settled, "episode_evidence": self.episode_evidence,
                "episode_switches": self.episode_switches}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the prior, the switch rate and the settled episodes' record.

        Args:
            state: from `state_dict` (a state without the record, from before rescore_every,
                restores it as None).
        """
        self.log_theta = state["log_theta"]
        self.eps = float(state["eps"])
        for key in ("argmax", "settled", "episode_evidence", "episode_switches"):
            setattr(self, key, state.get(key))

    def posterior(self, model: GaussianPolicy, data: TrainingData) -> tuple[torch.Tensor, float]:
        """The E-step under the current decoder: lambda [T, N, K] and the log evidence.

        Args:
            model: the decoder.
            data: the unlabelled data.

        Returns:
            (lambda [T, N, K], log evidence) under cfg.posterior with the current theta (uniform
            until learned) or eps; nothing is updated.
        """
        _, _, k = data.shape
        if self.cfg.posterior == "chain":
            lam, log_evidence, _ = chain_e_step(self.log_lik(model, data), data.horizon, self.eps)
            return lam, log_evidence
        log_theta = self.log_theta if self.log_theta is not None else uniform_log_prior(k, data.device)
        return e_step(self.log_lik(model, data), log_theta, data.horizon, self.cfg.posterior,
                      self.cfg.one_goal_per_agent)


def posterior_of(model: GaussianPolicy, demos: Demonstrations, cfg: TrainConfig) -> np.ndarray:
    """The E-step posterior lambda [M, H, N, K] of a trained decoder on any dataset.

    Uses the run's posterior settings with a uniform prior; labels are never read.

    Args:
        model: the trained decoder (the data goes to its device).
        demos: the dataset (its unlabelled view is read).
        cfg: the run's configuration; the chain runs at cfg.switch_rate, not a learned eps
            (lga.methods.inferred_assignment loads the method's state for that).

    Returns:
        [M, H, N, K] float numpy array, rows summing to one.
    """
    data = TrainingData.from_demonstrations(demos, next(model.parameters()).device,
                                          cfg.candidate_count(demos.n_goals))
    lam, _ = LatentGoalAllocation(cfg).posterior(model, data)
    return lam.view(data.n_episodes, data.horizon, *lam.shape[1:]).cpu().numpy()
