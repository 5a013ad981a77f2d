"""Agents that commit once, late: lga's commitment chain (TrainConfig.commitment, the default
where it applies: the chain over maps with uncommitted agents, on vector data with positions).

Model. Beside the chain over goal maps, each agent i of an episode carries c_i^t, uncommitted
or committed. It is uncommitted at the first step with probability u (`first`), commits between
steps t and t + 1 with the hazard h_t, and stays committed for good:

    p(c^0 = uncommitted) = u,   p(c^(t+1) = committed | c^t = uncommitted) = h_t.

A committed agent's action is scored as lga.methods.off_model scores it: its goal, the off-model
share and a share s_t of steps where it waits where it stands (stopped by another agent, say).
An uncommitted one's by hindsight goals, the decoder with the agent's own position j steps later as
its goal, mixed over HINDSIGHT_LAGS with learned weights w_j:

    p(a^t | uncommitted) = sum_j w_j pi(a^t | o^t, g = p^(t + j)).

Lag 0 is waiting where it stands; longer lags are drifting towards where it will be. Because the
phase comes once, before the agent commits, a turn from one goal to another mid-episode cannot be
read as uncommitted: it stays a switch of the chain over maps.

Posterior. A structured mean field q(z) prod_i q(c_i) (lga.methods.lga): q(z) is the chain over
maps with agent i's step t weighted by q(c_i^t = committed), and each q(c_i) is the exact
two-state forward-backward here (`commitment_posterior`) with the committed step scored by
sum_k lambda_ik log p(a | g_k). Each E-step starts from the commitment prior's marginals and
makes passes of q(z), then q(c) (`commitment_sweeps`): one, and two on small data, so that there
q(z) is computed once under each agent's own q(c) and not only under the prior's marginals,
which on small datasets can mislabel whole episodes. Each pass is one more run of the chain,
which at many agents is most of the E-step, and on larger data one pass gave the same labels.
The E-step's evidence is the mean field's bound on log p(a), which the EM restarts compare. The
M-steps read q(c)'s expected counts: u and h_t (`commitment_m_step`), the lag weights
(`hindsight_m_step`) and s_t (the committed steps' share, weighted by q(c)).
docs/decisions/sharing.md has the design and its measurements.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from lga.config import SMALL_DATA_AGENT_STEPS

HINDSIGHT_LAGS = (0, 4)  # steps ahead whose own position an uncommitted agent heads for
COMMITMENT_SWEEPS = 1  # q(z) -> q(c) passes per E-step, from the commitment prior's marginals
SMALL_DATA_SWEEPS = 2  # those passes on at most SMALL_DATA_AGENT_STEPS agent-steps
FIRST_START = 0.05  # u to start from: few agents uncommitted at the first step
HAZARD_START = 0.5  # h_t to start from
HAZARD_PRIOR = 1e-3  # pseudo-counts of each outcome in h_t's M-step (its Beta prior), and u's bounds


class CommitmentPosterior(NamedTuple):
    """q(c) for every (episode, agent) and the expected counts its M-steps read."""

    committed: torch.Tensor  # [M, H, N] q(c^t = committed)
    commits: torch.Tensor  # [H - 1] expected uncommitted -> committed moves at t -> t + 1
    waits: torch.Tensor  # [H - 1] expected uncommitted -> uncommitted stays there
    first: float  # the expected share uncommitted at the first step
    log_evidence: float  # sum over (episode, agent) of log p(a_i | its scores), the chains' normalisers


def commitment_sweeps(agent_steps: int) -> int:
    """q(z) -> q(c) passes per E-step on data of T N agent-steps (module docstring)."""
    return SMALL_DATA_SWEEPS if agent_steps <= SMALL_DATA_AGENT_STEPS else COMMITMENT_SWEEPS


def hindsight_prior() -> torch.Tensor:
    """The lag weights w to start from [J]: half on waiting (lag 0), the rest spread evenly."""
    rest = len(HINDSIGHT_LAGS) - 1
    return torch.tensor([0.5] + [0.5 / rest] * rest, dtype=torch.float64)


def commitment_posterior(log_committed: torch.Tensor, log_uncommitted: torch.Tensor, first: float,
                         hazard: torch.Tensor) -> CommitmentPosterior:
    """Exact forward-backward of the once-only commitment chain, batched over (episode, agent).

    Args:
        log_committed: [M, H, N] each step's log-likelihood if committed.
        log_uncommitted: [M, H, N] each step's log-likelihood if uncommitted (0 at a step nobody
            observed, which the chain then crosses on its prior alone, as it does log_committed).
        first: u, the prior probability of being uncommitted at the first step, in (0, 1).
        hazard: [H - 1] h_t, each in (0, 1).

    Returns:
        The posterior marginals, expected counts (float64) and log normaliser.
    """
    e_c, e_u = log_committed.double(), log_uncommitted.double()
    m, h, n = e_c.shape
    log_h, log_stay = hazard.double().log(), torch.log1p(-hazard.double())  # [H - 1]
    # forward: alpha_u, alpha_c [M, H, N], log p(a^0..t, c^t)
    alpha_u, alpha_c = torch.empty_like(e_c), torch.empty_like(e_c)
    alpha_u[:, 0] = math.log(first) + e_u[:, 0]
    alpha_c[:, 0] = math.log1p(-first) + e_c[:, 0]
    for t in range(h - 1):
        alpha_u[:, t + 1] = alpha_u[:, t] + log_stay[t] + e_u[:, t + 1]
        alpha_c[:, t + 1] = torch.logaddexp(alpha_c[:, t], alpha_u[:, t] + log_h[t]) + e_c[:, t + 1]
    # backward: beta_u, beta_c [M, H, N], log p(a^(t+1)..H-1 | c^t)
    beta_u, beta_c = torch.zeros_like(e_c), torch.zeros_like(e_c)
    for t in range(h - 2, -1, -1):
        beta_c[:, t] = e_c[:, t + 1] + beta_c[:, t + 1]
        beta_u[:, t] = torch.logaddexp(log_stay[t] + e_u[:, t + 1] + beta_u[:, t + 1],
                                       log_h[t] + beta_c[:, t])
    log_z = torch.logaddexp(alpha_u[:, -1], alpha_c[:, -1])  # [M, N]
    uncommitted = torch.exp(alpha_u + beta_u - log_z[:, None])  # [M, H, N]
    # the expected moves out of "uncommitted" between t and t + 1, summed over episodes and agents
    from_u = alpha_u[:, :-1] - log_z[:, None]  # [M, H - 1, N]
    commits = torch.exp(from_u + log_h[None, :, None] + e_c[:, 1:] + beta_c[:, 1:]).sum((0, 2))
    waits = torch.exp(from_u + log_stay[None, :, None] + e_u[:, 1:] + beta_u[:, 1:]).sum((0, 2))
    return CommitmentPosterior(1.0 - uncommitted, commits, waits, float(uncommitted[:, 0].mean()),
                               float(log_z.sum()))


def commitment_m_step(post: CommitmentPosterior) -> tuple[float, torch.Tensor]:
    """(u, h [H - 1]): the expected share uncommitted at the first step, and per step the
    expected commitments over the expected agents still uncommitted, under a Beta prior of
    HAZARD_PRIOR pseudo-counts each way (a step no agent is uncommitted at gets h = 1/2); both
    kept inside [HAZARD_PRIOR / 10, 1 - HAZARD_PRIOR / 10].
    """
    lo = HAZARD_PRIOR / 10
    first = min(max(post.first, lo), 1.0 - lo)
    hazard = (post.commits + HAZARD_PRIOR) / (post.commits + post.waits + 2 * HAZARD_PRIOR)
    return first, hazard.clamp(lo, 1.0 - lo)


def hindsight_m_step(log_hindsight: torch.Tensor, log_weights: torch.Tensor,
                     uncommitted: torch.Tensor) -> torch.Tensor:
    """The lag weights w [J]: each lag's share of the uncommitted responsibility, plus one
    pseudo-count per lag so no lag's weight reaches 0 (a fixed point of EM).

    Args:
        log_hindsight: [T, N, J] log pi(a | o, g = p^(t + j)) for each lag.
        log_weights: [J] the current log w.
        uncommitted: [T, N] q(c = uncommitted) times the agent-step's weight (0 where unobserved).
    """
    resp = torch.softmax(log_hindsight.double() + log_weights.double(), -1)  # [T, N, J]
    counts = (resp * uncommitted.double()[..., None]).sum((0, 1)).cpu() + 1.0  # [J]
    return counts / counts.sum()
