"""The chain over joint maps: LGA's temporal posterior where agents may share goals.

Model. In episode m at step t agent i acts for goal z_t(i), z_t in [K]^N any of the S = K^N joint
maps. The first map is drawn from a prior pi over maps and

    p(z_t = s' | z_{t-1} = s) = A(s, s') = (1 - eps) [s' = s] + eps pi(s') / (1 - pi(s)) [s' != s]:

stay with probability 1 - eps, else move to another map drawn from pi without the current one.
With the exclusivity prior pi_beta (lga.methods.exclusivity) at beta -> infinity and K >= N,
pi is uniform over the P injective maps and A is the one-goal-per-agent chain of
lga.methods.chain (eps / (P - 1) per other map); at beta = 0 the agents' goals are a priori
independent and shared freely. The input is the decoder's emission log-likelihood
log_lik [M, H, N, K]; a map's emission is e_t(s) = sum_i log_lik[t, i, s(i)].

A is "identity plus rank one", so one step costs O(S):
sum_s p(s) A(s, s') = (1 - eps) p(s') + eps pi(s') (W - w(s')) with w(s) = p(s) / (1 - pi(s)),
W = sum_s w(s), and W - w(s') taken without cancellation as in lga.methods.chain._log_others.

pi may also vary per episode and step (log_pi [M, H, S] or broadcastable, the prior of a jump
into step t), which the per-agent approximation past the enumeration limit uses
(lga.methods.agent_chains). Everything is float64 on the CPU, batched over episodes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from lga.methods.chain import _log_others, _normalise


class JointChainPosterior(NamedTuple):
    """The joint chain's E-step, per episode."""

    lam: torch.Tensor  # [M, H, N, K] marginals p(z_t(i) = k | a)
    log_evidence: torch.Tensor  # [M] log p(a | o, G)
    switches: torch.Tensor  # [M] expected jumps, summed over t = 2..H
    start_pairs: torch.Tensor  # [M] E[C(z_1)]: shared pairs of the first map
    jump_pairs: torch.Tensor  # [M] sum over t of E[C(z_t) [jump into t]]: shared pairs of jump targets


def _log_rest(log_w: torch.Tensor) -> torch.Tensor:
    """log(W - w(s)) for unnormalised log_w [..., S], W = sum_s w(s): the mass of every other state."""
    log_total = torch.logsumexp(log_w, -1, keepdim=True)
    return log_total + _log_others(log_w - log_total)


def _map_codes(maps: torch.Tensor, k: int) -> torch.Tensor:
    """One-hot codes of maps [S, N] -> [S, N K] float64, so e_t = log_lik [.., N K] @ codes.T."""
    return torch.nn.functional.one_hot(maps, k).reshape(len(maps), -1).double()


def joint_chain_posterior(log_lik: torch.Tensor, eps: float, log_pi: torch.Tensor, maps: torch.Tensor,
                          pairs: torch.Tensor) -> JointChainPosterior:
    """Forward-backward over the S joint maps.

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods.
        eps: the switch rate per step, in [0, 1).
        log_pi: [S] or [M, H, S] (or broadcastable) float64 log prior of the first map (at t = 0)
            and of a jump into step t; normalised over S at each step.
        maps: [S, N] long, the states (joint_maps, or a subset with log_pi over it).
        pairs: [S] float64 C(s), shared pairs of each map (for beta's M-step).

    Returns:
        JointChainPosterior, per episode.
    """
    m, h, n, k = log_lik.shape
    s_count = len(maps)
    codes = _map_codes(maps, k)  # [S, N K]
    score = log_lik.reshape(m, h, n * k) @ codes.T  # e_t(s)  [M, H, S]
    log_pi = torch.broadcast_to(log_pi, (m, h, s_count))  # [M, H, S]
    if s_count == 1:  # one map: nothing to infer, nothing to switch
        zeros = torch.zeros(m, dtype=torch.float64)
        lam = _map_codes(maps, k).view(1, 1, n, k).expand(m, h, n, k).clone()
        return JointChainPosterior(lam, score.sum((1, 2)), zeros, zeros + pairs[0], zeros)
    log_leave = torch.log1p(-torch.exp(log_pi).clamp_max(1.0 - 1e-12))  # log(1 - pi(s))  [M, H, S]
    log_stay = math.log1p(-eps)
    log_eps = math.log(eps) if eps > 0 else -math.inf

    log_alpha = torch.empty_like(score)  # filtered p(z_t | a_1..t)  [M, H, S]
    log_c = torch.empty(m, h, dtype=score.dtype)  # log p(a_t | a_<t)
    for t in range(h):
        if t == 0:
            log_prior = log_pi[:, 0]
        else:
            # a jump into t leaves the state held at t - 1, which pi(.) of step t prices
            rest = _log_rest(log_alpha[:, t - 1] - log_leave[:, t])  # log(W - w(s'))
            log_prior = torch.logaddexp(log_stay + log_alpha[:, t - 1], log_eps + log_pi[:, t] + rest)
        log_alpha[:, t], log_c[:, t] = _normalise(log_prior + score[:, t])

    log_beta = torch.zeros_like(score)  # p(a_t+1..H | z_t), up to a constant per step
    switches = torch.zeros(m, dtype=score.dtype)
    jump_pairs = torch.zeros(m, dtype=score.dtype)
    for t in range(h - 1, 0, -1):
        log_next, _ = _normalise(score[:, t] + log_beta[:, t])  # [M, S]
        moved = _log_rest(log_pi[:, t] + log_next)  # log sum_{s' != s} pi(s') next(s')
        log_beta[:, t - 1] = torch.logaddexp(log_stay + log_next, log_eps - log_leave[:, t] + moved)
        # the pair (t - 1, t): stay, or jump into s' (summed directly: tiny with a tiny eps)
        stay = log_stay + torch.logsumexp(log_alpha[:, t - 1] + log_next, -1)  # [M]
        into = (log_eps + log_pi[:, t] + log_next
                + _log_rest(log_alpha[:, t - 1] - log_leave[:, t]))  # jump into s'  [M, S]
        jump = torch.logsumexp(into, -1)
        total = torch.logaddexp(stay, jump)
        switches += torch.exp(jump - total)
        jump_pairs += (torch.exp(into - total[:, None]) * pairs).sum(-1)

    gamma = torch.softmax(log_alpha + log_beta, -1)  # p(z_t = s | a)  [M, H, S]
    lam = (gamma @ codes).reshape(m, h, n, k)
    start_pairs = (gamma[:, 0] * pairs).sum(-1)
    return JointChainPosterior(lam, log_c.sum(1), switches, start_pairs, jump_pairs)


def joint_chain_viterbi(log_lik: torch.Tensor, eps: float, log_pi: torch.Tensor,
                        maps: torch.Tensor) -> torch.Tensor:
    """The most probable path of joint maps [M, H, N] long, exact.

    delta_t(s') = e_t(s') + max(log(1 - eps) + delta(s'), log eps + log pi(s') + max_{s != s'}
    (delta(s) - log(1 - pi(s)))): the best other state is the best overall unless that is s'
    itself, then the second best (O(S) per step).

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods.
        eps: the switch rate per step, in [0, 1).
        log_pi: [S] float64 log prior of the first map and of jump targets.
        maps: [S, N] long, the states.

    Returns:
        [M, H, N] long: agent i's goal at [m, t, i].
    """
    m, h, n, k = log_lik.shape
    s_count = len(maps)
    score = log_lik.reshape(m, h, n * k) @ _map_codes(maps, k).T  # [M, H, S]
    if s_count == 1:
        return maps[torch.zeros(m, h, dtype=torch.long)]
    log_leave = torch.log1p(-torch.exp(log_pi).clamp_max(1.0 - 1e-12))  # [S]
    log_stay = math.log1p(-eps)
    log_eps = math.log(eps) if eps > 0 else -math.inf
    delta = score[:, 0] + log_pi  # [M, S]
    stayed = torch.ones(m, h, s_count, dtype=torch.bool)
    came_from = torch.zeros(m, h, s_count, dtype=torch.long)
    for t in range(1, h):
        value = delta - log_leave  # [M, S]
        top = value.topk(2, -1)  # the best and second-best source
        best_is_self = top.indices[:, :1] == torch.arange(s_count)  # [M, S]
        other = torch.where(best_is_self, top.values[:, 1:], top.values[:, :1])  # [M, S]
        source = torch.where(best_is_self, top.indices[:, 1:], top.indices[:, :1])
        stay = log_stay + delta
        move = log_eps + log_pi + other
        stayed[:, t] = stay >= move
        came_from[:, t] = source
        delta = score[:, t] + torch.maximum(stay, move)
    state = torch.empty(m, h, dtype=torch.long)
    state[:, h - 1] = delta.argmax(-1)
    for t in range(h - 1, 0, -1):
        s = state[:, t, None]
        state[:, t - 1] = torch.where(stayed[:, t].gather(1, s), s, came_from[:, t].gather(1, s))[:, 0]
    return maps[state]  # [M, H, N]


def joint_log_joint(log_lik: torch.Tensor, eps: float, log_pi: torch.Tensor, maps: torch.Tensor,
                    paths: torch.Tensor) -> torch.Tensor:
    """log p(a, z_1..H) of paths [M, H, N] under the joint chain  [M] (paths' maps must be in `maps`).

    Args:
        log_lik: [M, H, N, K] emission log-likelihoods.
        eps: the switch rate per step.
        log_pi: [S] log prior over `maps`.
        maps: [S, N] long, the states.
        paths: [M, H, N] long.

    Returns:
        [M] float64.
    """
    m, h, n, k = log_lik.shape
    base = k ** torch.arange(n - 1, -1, -1)  # a map's index in product order, for joint_maps
    lookup = torch.full((k ** n,), -1, dtype=torch.long)
    lookup[(maps * base).sum(-1)] = torch.arange(len(maps))
    state = lookup[(paths * base).sum(-1)]  # [M, H]
    emission = log_lik.gather(3, paths[..., None])[..., 0].sum((1, 2))  # [M]
    log_leave = torch.log1p(-torch.exp(log_pi).clamp_max(1.0 - 1e-12))
    total = emission + log_pi[state[:, 0]]
    if h > 1:
        stays = state[:, 1:] == state[:, :-1]  # [M, H - 1]
        log_eps = math.log(eps) if eps > 0 else -math.inf
        move = log_eps + log_pi[state[:, 1:]] - log_leave[state[:, :-1]]
        total = total + torch.where(stays, math.log1p(-eps), move).sum(1)
    return total
