"""Actions the decoder's goals do not explain, in lga's E-step.

Each action is scored as a mixture (`mixture_log_likelihood`)

    (1 - r - s_t) pi(a | o, g_k) + r u(a) + s_t pi(a | o, g = p):

- a share r of off-model actions drawn uniformly over the actions' range (u): a collision the
  decoder has not learned then costs at most log(r u) against every goal instead of tens of
  nats against the true one, and does not make the chain jump;
- a share s_t, one per step t of the episode and learned by EM, of agents that pursue no goal
  yet (they wait, or drift where they are before they commit): their action is scored by the
  decoder itself with the agent's own position p as its goal, what an agent does with nothing to
  head for. A late start is then explained as that, not as a goal and a switch, and the labels
  of those steps are the goal the chain carries over them: the one the agent then pursues.
  (Where the data has no positions, or the decoder reads images, s_t is 0.)

The M-step of s_t is each step's expected uncommitted share over the real agent-steps, pooled
toward the share over all steps by a Beta prior of UNCOMMITTED_PRIOR pseudo agent-steps
(`uncommitted_m_step`), from the split of lambda by the mixture (`on_model_weights`). The
decoder itself is fitted to lambda (eq. 8), every part of each weight: fitted to the goal part
alone, a late start left its first, standing steps to one goal-conditioned rule ("at rest,
stay") that held agents still in rollouts (docs/decisions/sharing.md).
"""

from __future__ import annotations

import math

import torch

from lga.methods.base import SCORE_ROWS, TrainingData
from lga.models import GaussianPolicy

# s_t's M-step keeps it in [SHARE_FLOOR, 1 - r - SHARE_FLOOR]: s = 0 would be a fixed point of EM
# (no uncommitted mass, hence s = 0 again), and the goals must keep some share.
SHARE_FLOOR = 1e-4
# Pseudo agent-steps at the share over all steps in each step's s_t: a step's own share decides
# once it has many more agent-steps than this (20 demonstrations of 3 agents: 60 per step).
UNCOMMITTED_PRIOR = 20.0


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
    keep = data.observed()  # [T, N]
    actions = data.actions[keep]  # [R, A]
    span = (actions.amax(0) - actions.amin(0)).double().clamp_min(2 * model.config.min_std)  # [A]
    return -float(span.log().sum())


def _per_step(rate: torch.Tensor, t: int, like: torch.Tensor) -> torch.Tensor:
    """A rate per step of the episode [H] as [T, 1] for T = M H flat steps."""
    return rate.to(like).repeat(t // len(rate))[:, None]


def robust_log_likelihood(log_lik: torch.Tensor, log_u: float, rate: float,
                          mask: torch.Tensor | None = None) -> torch.Tensor:
    """log((1 - rate) pi(a | o, g) + rate u(a)) for log_lik = log pi  [T, N, K]: the emission
    with a share `rate` of off-model actions drawn with density u and nothing uncommitted.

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


@torch.no_grad()
def self_log_likelihood(model: GaussianPolicy, data: TrainingData, lags: tuple[int, ...] = (0,)
                        ) -> torch.Tensor | None:
    """log pi(a_i^t | o_i^t, g = p_i^(t + j)) for each lag j: each agent's action with its own
    position j steps later as its goal (its last observed one up to then: never in the padding of
    a ragged episode, nor where nobody observed it), [T, N, J] (zero at agent-steps not
    observed); None without positions or for image decoders. Lag 0, the default, is the agent's
    own position: what it does with nothing to head for.
    """
    if data.positions is None or model.encoder is not None:
        return None
    t, n, g = data.shape[0], data.shape[1], data.positions.shape[-1]
    m, h, j = data.n_episodes, data.horizon, len(lags)
    observed = data.observed()  # [T, N]
    step = torch.arange(h, device=data.device)  # [H]
    # each (episode, step, agent)'s last observed step up to it  [M, H, N]; -1 (read as 0) only
    # before the agent's first observed step, where its output is zeroed anyway
    seen = torch.where(observed.view(m, h, n), step[:, None], -1).cummax(1).values
    later = [seen[:, (step + lag).clamp_max(h - 1)].clamp_min(0) for lag in lags]  # [M, H, N] each
    episode = torch.arange(m, device=data.device)[:, None, None]  # [M, 1, 1]
    agent = torch.arange(n, device=data.device)[None, None, :]  # [1, 1, N]
    by_episode = data.positions.view(m, h, n, g)
    goals = torch.stack([by_episode[episode, s, agent] for s in later], 3)  # [M, H, N, J, G]
    goals = goals.view(t, n * j, g)
    out = torch.empty(t, n, j, dtype=data.obs.dtype, device=data.device)
    rows = max(1, SCORE_ROWS // (n * j))
    # agent i's "goals" are its own J later positions, columns i J .. i J + J - 1
    own = torch.arange(n * j, device=data.device).view(1, n, j)
    for s in range(0, t, rows):
        e = min(s + rows, t)
        pos = data.positions[s:e]
        feats = None if data.features is None else data.features[s:e]
        out[s:e] = model.score_goals(data.obs[s:e], feats, goals[s:e], pos, data.actions[s:e],
                                     own.expand(e - s, n, j))
    return out.mul_(observed[..., None])


def mixture_log_likelihood(log_lik: torch.Tensor, log_u: float, rate: float, log_self: torch.Tensor,
                           share: torch.Tensor, mask: torch.Tensor | None = None,
                           present: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The emission log((1 - r - s_t) pi_k + r u + s_t pi_self) [T, N, K] and its goal-free part
    log(r u + s_t pi_self) [T, N] (module docstring).

    Args:
        log_lik: [T, N, K] log pi(a | o, g_k), T = M H.
        log_u: log u(a).
        rate: r, the uniform share, in [0, 1).
        log_self: [T, N] log pi(a | o, g = p) (self_log_likelihood).
        share: [H] s_t, each in (0, 1 - r).
        mask: [T] bool, the real steps (None: all); padded steps stay 0.
        present: [T, N] bool, the observed agent-steps (None: all); the others stay 0.

    Returns:
        (emission [T, N, K] in log_lik's storage, which it overwrites; goal-free part [T, N]),
        log_lik's dtype.
    """
    s = _per_step(share, log_lik.shape[0], log_lik)  # [T, 1]
    free = torch.log(s) + log_self  # [T, N]
    if rate > 0:
        uniform = torch.tensor(math.log(rate) + log_u, dtype=free.dtype, device=free.device)
        free = torch.logaddexp(free, uniform)
    # in place: at many agents [T, N, K] is the E-step's largest tensor
    emission = log_lik.add_(torch.log1p(-rate - s)[..., None])
    torch.logaddexp(emission, free[..., None], out=emission)
    if mask is not None:
        emission.mul_(mask[:, None, None])
        free = free * mask[:, None]
    if present is not None:
        emission.mul_(present[:, :, None])
        free = free * present
    return emission, free


def on_model_weights(lam: torch.Tensor, emission: torch.Tensor, free: torch.Tensor, share: torch.Tensor,
                     log_self: torch.Tensor, horizon: int, mask: torch.Tensor | None = None,
                     present: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The decoder's weights lambda_ik (goal part of the emission) / emission_k and, per step of
    the episode, the expected uncommitted agent-steps sum_m,i sum_k lambda_ik s_t pi_self /
    emission_k and the real agent-steps.

    Given z = k, the action is goal-free with probability exp(free - emission_k), uncommitted
    with exp(log s_t + log_self - emission_k): the E-step over (z, part) is exact, lambda times
    that split. Computed in `emission`'s memory, which it overwrites.

    Args:
        lam: [T, N, K] the posterior, rows summing to one.
        emission: [T, N, K] mixture_log_likelihood's emission (overwritten).
        free: [T, N] its goal-free part.
        share: [H] s_t.
        log_self: [T, N] log pi(a | o, g = p).
        horizon: H.
        mask: [T] bool, the real steps (None: all); padded steps get weight 0 and count nothing.
        present: [T, N] bool, the observed agent-steps (None: all); the others likewise. Or
            each agent-step's weight in [0, 1]: the commitment chain's q(committed) times it.

    Returns:
        (weights [T, N, K] in emission's storage; uncommitted agent-steps [H] and real, observed
        agent-steps [H], float64 on the CPU).
    """
    t, n, _ = emission.shape
    uncommitted = torch.log(_per_step(share, t, emission)) + log_self  # [T, N]
    weights = emission.neg_().add_(free[..., None]).exp_().neg_().add_(1.0)  # 1 - p(goal-free | k)
    weights.clamp_(0.0, 1.0).mul_(lam)
    # p(uncommitted | k) = p(goal-free | k) s_t pi_self / (goal-free part), so under lambda it is
    # (1 - sum_k weights_k) exp(uncommitted - free): no second [T, N, K] tensor
    taken = (1.0 - weights.sum(-1)).clamp_min(0.0) * torch.exp(uncommitted - free)  # [T, N]
    real = torch.ones(t, n, dtype=torch.float64, device=emission.device)  # [T, N] what counts
    if mask is not None:
        real = real * mask[:, None]
    if present is not None:
        real = real * present
    weights.mul_(real[..., None].to(weights.dtype))
    taken = taken * real
    per_step = taken.sum(1, dtype=torch.float64).view(-1, horizon).sum(0)  # [H]
    agent_steps = real.sum(1).view(-1, horizon).sum(0)  # [H]
    return weights, per_step.cpu(), agent_steps.cpu()


def uncommitted_m_step(uncommitted: torch.Tensor, agent_steps: torch.Tensor, rate: float,
                       prior: float = UNCOMMITTED_PRIOR) -> torch.Tensor:
    """s_t = (u_t + prior s) / (n_t + prior) with s = sum u / sum n the share over all steps:
    each step's expected uncommitted share, pooled toward the overall one (a Beta prior of
    `prior` pseudo agent-steps at s), clamped to [SHARE_FLOOR, 1 - rate - SHARE_FLOOR].

    Args:
        uncommitted: [H] expected uncommitted agent-steps at each step of the episode.
        agent_steps: [H] real agent-steps there.
        rate: r, the uniform share beside it.
        prior: the pseudo agent-steps.

    Returns:
        [H] float64 shares (SHARE_FLOOR where there is nothing at all).
    """
    total = float(agent_steps.sum())
    overall = float(uncommitted.sum()) / total if total > 0 else SHARE_FLOOR
    share = (uncommitted + prior * overall) / (agent_steps + prior)
    return share.clamp(SHARE_FLOOR, 1.0 - rate - SHARE_FLOOR).double()
