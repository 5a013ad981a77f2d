"""Latent Goal Allocation by variational EM (Appendix B).

E-step, eq. (7): lambda_ik^t ∝ theta_k N(a_i^t; mu_ik^t, Sigma_ik^t), in log space.
M-step, eq. (8): the shared trainer fits the decoder on lambda-weighted pairs (lga.m_step).

The default posterior is a chain over the steps of an episode (`posterior="chain"`): the joint
map of agents to goals stays with probability 1 - eps and otherwise jumps to another map drawn
from an exclusivity prior pi_beta(z) ∝ exp(-beta C(z)), C the pairs of agents sharing a goal
(lga.methods.sharing). EM learns eps (expected switches, under a Beta prior that does not
invent switches on little data), beta (large where goals are never shared, small where they
are) and when agents commit: each agent pursues no goal yet until it commits, once
(lga.methods.commitment: waiting or drifting first, a structured mean field beside the chain over
maps), and a committed agent waits where it stands at a share of steps per step of the episode
(lga.methods.off_model; without positions or vector observations that share alone); the M-step
fits the decoder to lambda, eq. (8). Kept for comparison: the same chain over
one-goal-per-agent maps (`one_goal_per_agent=True`, lga.methods.chain), the posterior tied
over an episode or per step (the paper's mean field), with or without one goal per agent
(lga.methods.posteriors).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from lga.config import Posterior, TrainConfig
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.methods.base import (
    Assignment,
    Loss,
    TrainingData,
    log_likelihood,
    uniform_log_prior,
    uniform_weights,
)
from lga.methods.chain import chain_posterior, switch_rate_m_step
from lga.methods.commitment import (
    FIRST_START,
    HAZARD_START,
    HINDSIGHT_LAGS,
    CommitmentPosterior,
    commitment_m_step,
    commitment_posterior,
    commitment_sweeps,
    hindsight_m_step,
    hindsight_prior,
)
from lga.methods.exclusivity import EXCLUSIVITY_CAP, exclusivity_m_step, expected_shared_pairs
from lga.methods.off_model import (  # noqa: F401 - re-exported: lga's E-step primitives
    mixture_log_likelihood,
    on_model_weights,
    robust_log_likelihood,
    self_log_likelihood,
    uncommitted_m_step,
    uniform_action_log_density,
)
from lga.methods.posteriors import (  # noqa: F401 - re-exported: lga's E-step primitives
    MAX_EXACT_MAPS,
    assignment_posterior,
    independent_posterior,
    injective_maps,
    sinkhorn_posterior,
)
from lga.methods.sharing import sharing_posterior
from lga.models import GaussianPolicy


def _per_episode_step(values: torch.Tensor, length: int, start: float) -> torch.Tensor:
    """A rate learned per step of the episode, cut or extended to `length` steps: its first
    `length` values, then its last one repeated (`start` where it has none).
    """
    if len(values) >= length:
        return values[:length]
    last = values[-1:] if len(values) else torch.full((1,), start, dtype=values.dtype)
    return torch.cat([values, last.expand(length - len(values))])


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


class _ChainStats(NamedTuple):
    """What the chain E-step hands the M-steps of eps and beta."""

    switches: float  # expected switches, padded transitions included
    route: str  # "one-goal", "joint" or "agents" (lga.methods.sharing)
    states: int  # states one chain ranges over
    draws: float  # draws from the exclusivity prior (first maps and jumps)
    pairs: float  # expected shared pairs over those draws


class _CommittedStep(NamedTuple):
    """What the E-step with the commitment chain hands its M-steps."""

    lam: torch.Tensor  # [T, N, K] in the decoder's dtype
    log_evidence: float  # the mean field's bound on log p(a)
    stats: _ChainStats | None  # the map chain's statistics
    post: CommitmentPosterior  # the last q(c)
    log_hindsight: torch.Tensor  # [T, N, J] log pi(a | o, g = p^(t + j))
    real: torch.Tensor  # [T, N] the real, observed agent-steps as 0 / 1
    log_goal: torch.Tensor  # [T, N, K] the committed steps' emission (mixture_log_likelihood)
    free: torch.Tensor  # [T, N] its goal-free part
    share: torch.Tensor  # [H] the waiting share s_t it was scored with


class LatentGoalAllocation:
    """Variational EM over the latent goal index z_i^t (Section 3, Appendix B)."""

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig, horizon: int, *, committing: bool) -> None:
        self.cfg = cfg
        self.committing = committing  # the E-step with the commitment chain (from_config decides)
        self.eps = cfg.switch_rate  # the chain's switch rate per step
        self.beta = EXCLUSIVITY_CAP if cfg.one_goal_per_agent else cfg.exclusivity  # pairs' prior cost
        # the share of agents that pursue no goal yet, per step of the episode  [H]
        self.share = torch.full((horizon,), cfg.uncommitted_rate, dtype=torch.float64)
        # committing (lga.methods.commitment): the share uncommitted at the first step, the
        # hazard of committing per step [H - 1] and the hindsight lags' weights [J]
        self.first_share = FIRST_START
        self.hazard = torch.full((max(horizon - 1, 0),), HAZARD_START, dtype=torch.float64)
        self.hindsight = hindsight_prior()

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> LatentGoalAllocation:
        """The registry's constructor; one goal per agent needs K >= N (an InputError otherwise).
        The commitment chain runs where cfg.commitment asks and it applies: the chain over maps
        with uncommitted agents, and hindsight goals, which need positions and vector observations.
        """
        if cfg.one_goal_per_agent and demos.n_goals < demos.n_agents:
            raise InputError(f"--data: K={demos.n_goals} goals for N={demos.n_agents} agents, but "
                             "--one-goal-per-agent needs K >= N; drop it (the default learns how "
                             "often agents share a goal)")
        committing = (cfg.commitment and cfg.posterior == "chain" and not cfg.one_goal_per_agent
                      and cfg.uncommitted and demos.positions is not None and len(demos.obs_shape) == 1)
        return cls(cfg, demos.horizon, committing=committing)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The E-step (eq. 7) under the current decoder, then the M-steps of what the prior and
        the emission learn (eps, beta, the uncommitted shares), used from the next E-step on.

        Args:
            model: the current decoder.
            data: the unlabelled training data.
            iteration: the 0-based EM iteration; 0 gives uniform weights (no E-step).

        Returns:
            lambda [T, N, K] and the log evidence; extras for the metrics: the values used
            ("switch_rate", "exclusivity", "uncommitted": the mean share) and the expected
            "switches" of real transitions.
        """
        if iteration == 0:
            # The untrained decoder's likelihoods are arbitrary, and an episode-tied posterior
            # would lock onto them: the first M-step fits every goal with equal weight instead.
            return Assignment(uniform_weights(data))
        cfg = self.cfg
        if self.committing:
            return self._assign_committed(model, data)
        emission, parts = self._emission(model, data)  # [T, N, K] the actions' part
        lam, log_evidence, stats = self._infer(self._with_extra(emission, data), data)
        extras = {} if stats is None else self._prior_m_steps(stats, data)
        lam = lam.to(emission.dtype)
        if parts is not None:
            free, log_self, share = parts
            extras["uncommitted"] = float(share.mean())
            _, taken, agent_steps = on_model_weights(lam, emission, free, share, log_self, data.horizon,
                                                     data.mask, data.present)
            self.share = uncommitted_m_step(taken, agent_steps, cfg.outlier_rate)
        return Assignment(lam, log_evidence, extras)

    def _assign_committed(self, model: GaussianPolicy, data: TrainingData) -> Assignment:
        """assign() with the commitment chain: the mean-field E-step, then the M-steps of eps and
        beta, of the commitment's first share and hazard, of the hindsight lags' weights and of the
        committed agents' per-step waiting share s_t; lambda goes with q(c = committed).
        """
        step = self._committed_e_step(model, data)
        extras = {} if step.stats is None else self._prior_m_steps(step.stats, data)
        self.first_share, self.hazard = commitment_m_step(step.post)
        real = step.real
        uncommitted = (1.0 - step.post.committed.reshape(real.shape)) * real  # [T, N]
        self.hindsight = hindsight_m_step(step.log_hindsight, self.hindsight.log().to(step.log_hindsight),
                                          uncommitted)
        # s_t's expected waiting steps among the committed agent-steps, each weighted by q(c)
        log_self = step.log_hindsight[..., HINDSIGHT_LAGS.index(0)].to(step.free)
        committed = step.post.committed.reshape(real.shape).to(real)
        _, waiting, committed_steps = on_model_weights(step.lam, step.log_goal, step.free, step.share,
                                                       log_self, data.horizon, None, real * committed)
        self.share = uncommitted_m_step(waiting, committed_steps, self.cfg.outlier_rate)
        extras["uncommitted"] = float(uncommitted.sum() / real.sum().clamp_min(1.0))
        return Assignment(step.lam, step.log_evidence, extras, committed=committed.to(step.lam))

    def _committed_e_step(self, model: GaussianPolicy, data: TrainingData) -> _CommittedStep:
        """The E-step with agents that commit once (lga.methods.commitment), a structured mean
        field q(z) prod_i q(c_i), `commitment_sweeps` passes from the commitment prior's marginals:
        q(z) from the chain over maps with agent i's step t scored by its goal weighted by
        q(c_i^t = committed) (uncommitted steps carry no evidence between maps), then each
        q(c_i) from its commitment chain with the committed step scored under lambda. A committed
        step's emission is the default's (lga.methods.off_model): the goal, the off-model share
        and the share s_t of steps a committed agent waits where it stands.
        """
        t, n, _ = data.shape
        m, h = data.n_episodes, data.horizon
        real = data.observed()  # [T, N]
        hindsight = self_log_likelihood(model, data, HINDSIGHT_LAGS)
        assert hindsight is not None, "from_config commits only on vector data with positions"
        log_hindsight = hindsight.double()  # [T, N, J], 0 where unobserved
        log_self = hindsight[..., HINDSIGHT_LAGS.index(0)]  # [T, N] waiting where it stands
        # committed: the goal's emission with the off-model and waiting shares [T, N, K], in the
        # decoder's dtype and in log_lik's storage (at many agents [T, N, K] is the E-step's
        # largest tensor), and its goal-free part [T, N]
        share = self._shares(h)
        log_u = uniform_action_log_density(model, data)
        log_goal, free = mixture_log_likelihood(log_likelihood(model, data), log_u, self.cfg.outlier_rate,
                                                log_self, share, data.mask, data.present)
        dtype = log_goal.dtype
        # uncommitted: the mixture over hindsight lags  [T, N]
        log_free = torch.logsumexp(log_hindsight + self.hindsight.log().to(log_hindsight), -1) * real
        hazard = self._hazard(h)
        # the prior's marginal q(c^t = committed): 1 - u prod_(s < t) (1 - h_s)  [T, N]
        stays = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1.0 - hazard, 0)])  # [H]
        still = self.first_share * stays
        committed = (1.0 - still).repeat(m)[:, None].expand(t, n)
        shared = self.extra_log_lik(data)
        for _ in range(commitment_sweeps(t * n)):
            scored = log_goal * committed.to(dtype)[..., None]  # [T, N, K]
            scored.add_(((1.0 - committed) * log_free).to(dtype)[..., None])
            if shared is not None:
                scored = scored.double() + shared
            lam, log_evidence, stats = self._infer(scored, data)
            del scored
            lam = lam.to(dtype)
            # the committed step under lambda, sum_k lambda_k log p(a | g_k)  [T, N]
            log_committed = torch.einsum("tnk,tnk->tn", lam, log_goal).double()
            post = commitment_posterior(log_committed.view(m, h, n), log_free.view(m, h, n), self.first_share,
                                        hazard)
            # The bound of q(z) q(c) with this pass's q(c): the map chain's evidence holds the
            # actions' term under the q(c) it was scored with; swap it for q(c)'s own normaliser.
            scored_under_old = float((committed * log_committed + (1.0 - committed) * log_free).sum())
            log_evidence += post.log_evidence - scored_under_old
            committed = post.committed.reshape(t, n)
        return _CommittedStep(lam, log_evidence, stats, post, log_hindsight, real.double(), log_goal, free,
                              share)

    def _hazard(self, horizon: int) -> torch.Tensor:
        """h_t for the H - 1 transitions of this data [H - 1]: as `_shares` does for s_t."""
        return _per_episode_step(self.hazard, max(horizon - 1, 0), HAZARD_START)

    def _infer(self, scored: torch.Tensor, data: TrainingData
               ) -> tuple[torch.Tensor, float, _ChainStats | None]:
        """The posterior cfg.posterior names under the current eps and beta, from the emission
        [T, N, K]: (lambda, log evidence, what the prior's M-steps read; None off the chain).
        """
        cfg = self.cfg
        _, n, k = data.shape
        m, h = data.n_episodes, data.horizon
        if cfg.posterior != "chain":
            lam, log_evidence = e_step(scored, uniform_log_prior(k, data.device), h, cfg.posterior,
                                       cfg.one_goal_per_agent)
            return lam, log_evidence, None
        if cfg.one_goal_per_agent:
            lam, log_evidence, switches = chain_e_step(scored, h, self.eps)
            return lam, log_evidence, _ChainStats(switches, "one-goal", math.perm(k, n), 0.0, 0.0)
        post = sharing_posterior(scored.view(m, h, n, k), self.eps, self.beta, dtype=scored.dtype)
        lam = post.lam.view(-1, n, k).to(device=scored.device)
        return lam, post.log_evidence, _ChainStats(post.switches, post.route, post.n_states, post.draws,
                                                   post.pairs)

    def _prior_m_steps(self, stats: _ChainStats, data: TrainingData) -> dict[str, float]:
        """The M-steps of eps and beta from the chain E-step's statistics; returns the extras
        for the metrics (the values the E-step used, and the expected switches of real transitions).
        """
        cfg = self.cfg
        _, n, k = data.shape
        real, padded = data.transitions()
        used_eps, used_beta = self.eps, self.beta
        route, draws, pairs = stats.route, stats.draws, stats.pairs
        chains = n if route == "agents" else 1  # the per-agent route's eps is per agent
        # A padded step's log-likelihood is 0, so the chain crosses ragged episodes' padding on
        # its prior alone: eps expected switches per padded transition, none of them data, and
        # their jump targets drawn from the prior.
        prior_switches = used_eps * padded * chains
        switches = max(stats.switches - prior_switches, 0.0)
        if cfg.learn_switch_rate:
            # M-step for the switch rate: eps = expected switches / (transitions + prior's stays).
            self.eps = switch_rate_m_step(switches, real * chains, stats.states, cfg.switch_prior)
        if cfg.learn_exclusivity and not cfg.one_goal_per_agent and route != "one-goal":
            draws -= prior_switches if route == "joint" else 0.0
            pairs -= prior_switches * expected_shared_pairs(used_beta, n, k) if route == "joint" else 0.0
            self.beta = exclusivity_m_step(pairs / max(draws, 1e-12), n, k)
        extras = {"switch_rate": used_eps, "switches": switches}
        if not cfg.one_goal_per_agent:
            extras["exclusivity"] = used_beta
        return extras

    def _shares(self, horizon: int) -> torch.Tensor:
        """s_t for the H steps of this data [H]: the learned ones, the last repeated past them
        (data with longer episodes than the run's).
        """
        return _per_episode_step(self.share, horizon, self.cfg.uncommitted_rate)

    def _emission(self, model: GaussianPolicy, data: TrainingData
                  ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
        """The E-step's emission log-likelihoods [T, N, K] (lga.methods.off_model): the decoder's
        with the off-model share, and with cfg.uncommitted the uncommitted share per step; then
        also (goal-free part [T, N], log pi(a | o, g = p) [T, N], s_t [H]) for its M-step.
        """
        log_u = uniform_action_log_density(model, data)
        log_lik = log_likelihood(model, data)
        log_self = self_log_likelihood(model, data) if self.cfg.uncommitted else None
        if log_self is not None:
            log_self = log_self[..., 0]  # lag 0: the agent's own position  [T, N]
        if log_self is None:
            robust = robust_log_likelihood(log_lik, log_u, self.cfg.outlier_rate, data.mask)
            # an agent-step nobody observed says nothing (robust is a new tensor unless rate is 0,
            # and log_likelihood already zeroes those agent-steps)
            return (robust if data.present is None or robust is log_lik
                    else robust.mul_(data.present[:, :, None])), None
        share = self._shares(data.horizon)
        emission, free = mixture_log_likelihood(log_lik, log_u, self.cfg.outlier_rate, log_self, share,
                                                data.mask, data.present)
        return emission, (free, log_self, share)

    def extra_log_lik(self, data: TrainingData) -> torch.Tensor | None:
        """log-likelihood terms [T, N, K] beside the actions' that every part of the emission
        shares (a subclass's, e.g. where each agent stands given its goal); None here.
        """
        return None

    def _with_extra(self, emission: torch.Tensor, data: TrainingData) -> torch.Tensor:
        """The emission [T, N, K] plus extra_log_lik's terms, where a subclass has them."""
        shared = self.extra_log_lik(data)
        return emission if shared is None else emission.double() + shared

    def log_lik(self, model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
        """The E-step's emission log-likelihoods [T, N, K] under the current shares."""
        return self._with_extra(self._emission(model, data)[0], data)

    def state_dict(self) -> dict[str, Any]:
        """What the next E-step uses beyond the decoder: the switch rate, the exclusivity, the
        uncommitted shares and, for cfg.commitment, the commitment chain's prior and lag weights.
        """
        return {"eps": self.eps, "beta": self.beta, "share": self.share, "first_share": self.first_share,
                "hazard": self.hazard, "hindsight": self.hindsight}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what state_dict saved (what `state` leaves out keeps its starting value)."""
        self.eps, self.beta = float(state.get("eps", self.eps)), float(state.get("beta", self.beta))
        self.share = torch.as_tensor(state.get("share", self.share), dtype=torch.float64).clone()
        self.first_share = float(state.get("first_share", self.first_share))
        self.hazard = torch.as_tensor(state.get("hazard", self.hazard), dtype=torch.float64).clone()
        self.hindsight = torch.as_tensor(state.get("hindsight", self.hindsight), dtype=torch.float64).clone()

    def posterior(self, model: GaussianPolicy, data: TrainingData) -> tuple[torch.Tensor, float]:
        """The E-step under the current decoder, eps, beta and r, without updating anything:
        (lambda [T, N, K], log evidence) under cfg.posterior with a uniform prior theta.
        """
        if self.committing:
            step = self._committed_e_step(model, data)
            return step.lam, step.log_evidence
        lam, log_evidence, _ = self._infer(self.log_lik(model, data), data)
        return lam, log_evidence
