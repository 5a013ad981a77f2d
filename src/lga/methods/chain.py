"""The temporal posterior of LGA: the assignment as a hidden Markov chain over injective maps.

Model. In episode m at step t, agent i acts a_i^t ~ N(mu_ik^t, Sigma_ik^t) for its goal
k = sigma_t(i), where sigma_t is an injective agent -> goal map (one goal per agent, K >= N, so
there are P = K! / (K - N)! maps). The input is the decoder's emission log-likelihood

    log_lik[m, t, i, k] = log N(a_i^t; mu_ik^t, Sigma_ik^t)      # [M, H, N, K], finite

with NO log theta added: the prior over maps is the chain's own, uniform at the first step.

Prior ("stay or jump"). sigma_1 is uniform over the P maps and

    p(sigma_t = s' | sigma_{t-1} = s) = A(s, s') = (1 - eps) [s' = s] + eps / (P - 1) [s' != s],

so eps is the switch rate. eps = 0 ties the map over the episode (today's episode-tied
posterior); eps = 1 - 1/P makes A uniform and the steps independent (today's per-step posterior).
A is "identity plus constant", so one step of the chain costs O(P), not O(P^2):
sum_s p(s) A(s, s') = (1 - eps) p(s') + eps / (P - 1) (1 - p(s')), with the mass of the other
maps, 1 - p(s'), computed without cancellation (`_log_others`).

The module, top to bottom: exact forward-backward over the P maps (`exact_chain_posterior`);
eps's M-step (`switch_rate_m_step`); exact Viterbi (`exact_chain_viterbi`); past the
enumeration limit, per-agent chains coupled through per-step goal prices
(`approx_chain_posterior`, `approx_chain_viterbi`); `chain_posterior` and `chain_viterbi` pick
one of the two. Everything is float64 and batched over episodes; only time steps are looped.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.methods.lga import injective_maps

EXACT_CHAIN_MAPS = 720  # exact forward-backward up to this many maps (N = K = 6); see benchmarks
EPS_FLOOR = 1e-6  # the M-step keeps eps here or above: eps = 0 would be a fixed point of EM
CHUNK_ELEMENTS = 2 ** 23  # episodes are processed in chunks of at most this many [H, P] entries
PRICE_SWEEPS = 2  # forward + backward sweeps that fit the approximation's goal prices
SINKHORN_ITERS = 10  # Sinkhorn iterations per step and sweep (warm-started)


class ChainPosterior(NamedTuple):
    lam: torch.Tensor  # [M, H, N, K] marginals p(sigma_t(i) = k | a, o, G)
    log_evidence: float  # sum over episodes of log p(a | o, G)
    expected_switches: float  # sum over episodes and t >= 2 of p(sigma_t != sigma_{t-1} | data)


# --- the stay-or-jump prior ----------------------------------------------------------------------

def _log_transition(eps: float, n_states: int) -> tuple[float, float]:
    """(log(1 - eps), log(eps / (S - 1))): staying, and moving to one given other state of S."""
    if n_states == 1:
        return 0.0, -math.inf  # no other state to move to
    log_stay = math.log1p(-eps) if eps < 1.0 else -math.inf
    log_move = math.log(eps) - math.log(n_states - 1) if eps > 0.0 else -math.inf
    return log_stay, log_move


def _log_others(log_p: torch.Tensor) -> torch.Tensor:
    """log(1 - p_s) for normalised log_p [..., S]: the mass of every other state, O(S).

    1 - p_s cancels only for the most probable state (elsewhere p_s <= 1/2 and log1p is exact),
    so that one entry is the log-sum-exp of the others instead.
    """
    top = log_p.argmax(-1, keepdim=True)  # [..., 1]
    others = torch.log1p(-torch.exp(log_p))  # [..., S]
    rest = torch.logsumexp(log_p.scatter(-1, top, -math.inf), -1, keepdim=True)  # [..., 1]
    return others.scatter(-1, top, rest)


def _predict(log_p: torch.Tensor, log_stay: float, log_move: float) -> torch.Tensor:
    """log sum_s p(s) A(s, s') for normalised log_p [..., S] -> [..., S] (A is symmetric)."""
    return torch.logaddexp(log_stay + log_p, log_move + _log_others(log_p))


def _normalise(log_w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log_w [..., S] -> (log_w - log Z, log Z [...]) with Z = sum_s exp(log_w)."""
    log_z = torch.logsumexp(log_w, -1)
    return log_w - log_z.unsqueeze(-1), log_z


def _switch_probability(log_prev: torch.Tensor, log_next: torch.Tensor, log_stay: float,
                        log_move: float) -> torch.Tensor:
    """p(state_t != state_{t-1} | data) from normalised log_prev (filtered, t-1) and log_next
    (emission times backward message, t), both [..., S] -> [...].

    The jump mass is summed directly, not taken as 1 - p(stay): with a tiny eps it is tiny.
    """
    stay = torch.logsumexp(log_stay + log_prev + log_next, -1)
    jump = torch.logsumexp(log_move + _log_others(log_prev) + log_next, -1)
    return torch.exp(jump - torch.logaddexp(stay, jump))


def _best_other(score: torch.Tensor) -> torch.Tensor:
    """max over s' != s of score[..., s'] for every s, from the top two  [..., S] -> [..., S]."""
    if score.shape[-1] == 1:
        return torch.full_like(score, -math.inf)
    top = score.topk(2, dim=-1)
    is_top = torch.arange(score.shape[-1], device=score.device) == top.indices[..., :1]
    return torch.where(is_top, top.values[..., 1:], top.values[..., :1])


def _max_step(delta: torch.Tensor, log_stay: float, log_move: float) -> tuple[torch.Tensor,
                                                                              torch.Tensor]:
    """max_s delta(s) + log A(s, s') for every s' [..., S], and whether staying attains it."""
    stay, move = log_stay + delta, log_move + _best_other(delta)
    return torch.maximum(stay, move), stay >= move


# --- exact forward-backward over the P maps -------------------------------------------------------

def _map_onehot(n: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The P injective maps [P, N] and their one-hot codes [P, N * K] (float64)."""
    maps = injective_maps(n, k)
    onehot = torch.nn.functional.one_hot(maps, k).reshape(len(maps), n * k).double()
    return maps, onehot


def exact_chain_posterior(log_lik: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor,
                                                                      torch.Tensor]:
    """Forward-backward over all P maps: (lambda [M, H, N, K], log evidence [M], switches [M])."""
    m, h, n, k = log_lik.shape
    maps, onehot = _map_onehot(n, k)
    p = len(maps)
    log_stay, log_move = _log_transition(eps, p)
    score = log_lik.reshape(m, h, n * k) @ onehot.T  # e_t(s) = sum_i log_lik[t, i, s(i)]  [M, H, P]

    # Forward (filtering): log_alpha[:, t] = log p(sigma_t | a_1..t), log_c[:, t] = log p(a_t | a_<t).
    log_alpha = torch.empty_like(score)  # [M, H, P]
    log_c = torch.empty(m, h, dtype=score.dtype)  # [M, H]
    log_prior = torch.full((m, p), -math.log(p), dtype=score.dtype)  # sigma_1 uniform  [M, P]
    for t in range(h):
        if t > 0:
            log_prior = _predict(log_alpha[:, t - 1], log_stay, log_move)
        log_alpha[:, t], log_c[:, t] = _normalise(log_prior + score[:, t])

    # Backward: log_beta[:, t] = log p(a_t+1..H | sigma_t) up to a constant per step; the switch
    # between t-1 and t is read off the same messages.
    log_beta = torch.zeros_like(score)  # [M, H, P]
    switches = torch.zeros(m, dtype=score.dtype)  # [M]
    for t in range(h - 1, 0, -1):
        log_next, _ = _normalise(score[:, t] + log_beta[:, t])  # [M, P]
        log_beta[:, t - 1] = _predict(log_next, log_stay, log_move)
        switches += _switch_probability(log_alpha[:, t - 1], log_next, log_stay, log_move)

    gamma = torch.softmax(log_alpha + log_beta, -1)  # p(sigma_t = s | a)  [M, H, P]
    lam = (gamma @ onehot).reshape(m, h, n, k)  # [M, H, N, K]
    return lam, log_c.sum(1), switches


# --- eps's M-step ---------------------------------------------------------------------------------

def switch_rate_m_step(expected_switches: float, n_episodes: int, horizon: int,
                       n_maps: int) -> float:
    """eps = E[#switches] / (M (H - 1)), clamped to [EPS_FLOOR, 1 - 1/P].

    The expected complete-data log prior is E[#stays] log(1 - eps) + E[#switches] log(eps/(P-1)),
    maximised at the switch share. The floor keeps EM from locking at eps = 0 (which yields no
    switches, hence eps = 0 again); the cap 1 - 1/P is the uniform transition, past which the
    prior would prefer changing goals. H = 1 has no transitions: the floor.
    """
    cap = 1.0 - 1.0 / n_maps
    if horizon < 2 or cap <= EPS_FLOOR:
        return min(EPS_FLOOR, cap)
    return min(max(expected_switches / (n_episodes * (horizon - 1)), EPS_FLOOR), cap)


# --- exact Viterbi --------------------------------------------------------------------------------

def exact_chain_viterbi(log_lik: torch.Tensor, eps: float) -> torch.Tensor:
    """The most probable path of maps argmax p(sigma_1..H | a), exact  [M, H, N] long."""
    m, h, n, k = log_lik.shape
    maps, onehot = _map_onehot(n, k)
    p = len(maps)
    log_stay, log_move = _log_transition(eps, p)
    score = log_lik.reshape(m, h, n * k) @ onehot.T  # [M, H, P]

    delta = score[:, 0] - math.log(p)  # best log p(a_1..t, path ending in s)  [M, P]
    stayed = torch.ones(m, h, p, dtype=torch.bool)  # did the best path into (t, s) stay?
    runner_up = torch.empty(m, h, 2, dtype=torch.long)  # the top two states at t - 1
    for t in range(1, h):
        runner_up[:, t] = delta.topk(min(2, p), -1).indices  # (one map: both slots the same)
        best, stayed[:, t] = _max_step(delta, log_stay, log_move)
        delta = score[:, t] + best

    state = torch.empty(m, h, dtype=torch.long)  # [M, H]
    state[:, h - 1] = delta.argmax(-1)
    for t in range(h - 1, 0, -1):
        s = state[:, t]
        stay = stayed[:, t].gather(1, s[:, None])[:, 0]
        top, second = runner_up[:, t, 0], runner_up[:, t, 1]
        state[:, t - 1] = torch.where(stay, s, torch.where(s == top, second, top))
    return maps[state]  # [M, H, N]


def chain_log_joint(log_lik: torch.Tensor, eps: float, paths: torch.Tensor) -> torch.Tensor:
    """log p(a, sigma_1..H) of given paths of injective maps [M, H, N] under the chain  [M]."""
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    log_stay, log_move = _log_transition(eps, p)
    emission = log_lik.gather(3, paths[..., None])[..., 0].sum((1, 2))  # [M]
    stays = (paths[:, 1:] == paths[:, :-1]).all(-1)  # [M, H - 1]
    transition = torch.where(stays, log_stay, log_move).sum(1) if h > 1 else 0.0
    return emission + transition - math.log(p)


# --- the approximation: per-agent chains coupled by per-step goal prices --------------------------
#
# Each agent's goal under the joint prior is itself a K-state stay-or-jump chain, with the rate
# eps_a = eps P (K - 1) / (K (P - 1)) at which a jump of the map changes that agent's goal. The
# approximation keeps these N chains (plus K - N identical "free slot" chains with no emissions,
# so that goals may stay unused) and replaces "one goal per agent at every step" by its
# expectation: at each step t every goal is held by exactly one chain on average. That is the
# I-projection of the independent chains onto those constraints; its solution tilts every chain
# by per-step goal prices v[m, t, k] (the dual variables) and minimises the convex dual
#
#     D(v) = sum_r w_r log Z_r(log_lik_r + v) - sum_{t,k} v[t, k]        (w_r = 1, or K - N),
#
# whose minimum approximates log p(a) (for eps = 0 it is a lower bound: the Sinkhorn bound on
# the permanent). Holding the other steps' prices, D's minimiser in v[t] is Sinkhorn on the
# chains' messages into step t, so a forward sweep (filter, fit v[t], move on) and a backward
# sweep (smooth, fit v[t]) are exact block-coordinate steps. With eps = 0 it is today's
# Sinkhorn posterior (`sinkhorn_posterior`) of the summed log-likelihoods.

def agent_switch_rate(eps: float, n: int, k: int) -> float:
    """The rate eps_a at which one agent's goal changes under the joint stay-or-jump prior."""
    p = math.perm(k, n)
    if p == 1:
        return 0.0
    return eps * (k - 1) / k * (p / (p - 1))


def _rows(log_lik: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The chains: N agents plus one free-slot row (K - N copies) when K > N.

    log_lik [M, H, N, K] -> (emissions [M, H, R, K], weights [R]).
    """
    m, h, n, k = log_lik.shape
    weight = torch.ones(n, dtype=log_lik.dtype)
    if k == n:
        return log_lik, weight
    free = torch.zeros(m, h, 1, k, dtype=log_lik.dtype)
    return torch.cat([log_lik, free], 2), torch.cat([weight, weight.new_tensor([k - n])])


def _fit_price(log_msg: torch.Tensor, price: torch.Tensor, weight: torch.Tensor,
               iters: int) -> torch.Tensor:
    """Sinkhorn for step t's prices: every goal held once in expectation.

    log_msg [M, R, K] (the chains' messages into step t, without the price), price [M, K] (warm
    start), weight [R] -> price [M, K].
    """
    for _ in range(iters):
        log_q, _ = _normalise(log_msg + price[:, None])  # each chain's goal at t  [M, R, K]
        held = (weight[:, None] * torch.exp(log_q)).sum(1)  # expected holders of each goal [M, K]
        price = price - torch.log(held)
    return price


def _fit_prices(rows: torch.Tensor, weight: torch.Tensor, log_stay: float, log_move: float,
                sweeps: int, iters: int) -> torch.Tensor:
    """The goal prices v [M, H, K] by forward and backward block-coordinate sweeps on D(v)."""
    m, h, r, k = rows.shape
    price = torch.zeros(m, h, k, dtype=rows.dtype)  # [M, H, K]
    log_alpha = torch.empty_like(rows)  # filtered, with the prices  [M, H, R, K]
    log_beta = torch.zeros_like(rows)  # backward messages  [M, H, R, K]
    first = torch.full((m, r, k), -math.log(k), dtype=rows.dtype)  # uniform goal at t = 1
    for _ in range(sweeps):
        for t in range(h):  # forward sweep: the prior into t is current, the backward message too
            log_prior = first if t == 0 else _predict(log_alpha[:, t - 1], log_stay, log_move)
            price[:, t] = _fit_price(log_prior + rows[:, t] + log_beta[:, t], price[:, t], weight,
                                     iters)
            log_alpha[:, t], _ = _normalise(log_prior + rows[:, t] + price[:, t, None])
        for t in range(h - 1, -1, -1):  # backward sweep: prices at > t are updated, < t are not
            if t < h - 1:
                log_next, _ = _normalise(rows[:, t + 1] + price[:, t + 1, None] + log_beta[:, t + 1])
                log_beta[:, t] = _predict(log_next, log_stay, log_move)
            log_prior = first if t == 0 else _predict(log_alpha[:, t - 1], log_stay, log_move)
            price[:, t] = _fit_price(log_prior + rows[:, t] + log_beta[:, t], price[:, t], weight,
                                     iters)
    return price


def approx_chain_posterior(log_lik: torch.Tensor, eps: float, sweeps: int = PRICE_SWEEPS,
                           iters: int = SINKHORN_ITERS) -> tuple[torch.Tensor, torch.Tensor,
                                                                 torch.Tensor]:
    """Per-agent chains with fitted goal prices: (lambda [M, H, N, K], D(v) [M], switches [M]).

    Rows of lambda sum to one exactly; columns sum to one (K = N) or at most one in expectation,
    to the sweeps' convergence. Switches are the agents' expected goal changes over the expected
    number of changed agents per jump of the map, N eps_a / eps (the M-step of eps_a in eps's
    units).
    """
    m, h, n, k = log_lik.shape
    rows, weight = _rows(log_lik)  # [M, H, R, K], [R]
    eps_a = agent_switch_rate(eps, n, k)
    log_stay, log_move = _log_transition(eps_a, k)
    price = _fit_prices(rows, weight, log_stay, log_move, sweeps, iters)  # [M, H, K]
    tilted = rows + price[:, :, None]  # [M, H, R, K]

    # One forward-backward of every chain under the fitted prices, as in the exact chain.
    log_alpha = torch.empty_like(rows)  # [M, H, R, K]
    log_c = torch.empty(m, h, rows.shape[2], dtype=rows.dtype)  # [M, H, R]
    log_prior = torch.full_like(rows[:, 0], -math.log(k))  # [M, R, K]
    for t in range(h):
        if t > 0:
            log_prior = _predict(log_alpha[:, t - 1], log_stay, log_move)
        log_alpha[:, t], log_c[:, t] = _normalise(log_prior + tilted[:, t])
    log_beta = torch.zeros_like(rows)
    changes = torch.zeros(m, dtype=rows.dtype)  # expected goal changes of the N agents  [M]
    for t in range(h - 1, 0, -1):
        log_next, _ = _normalise(tilted[:, t] + log_beta[:, t])
        log_beta[:, t - 1] = _predict(log_next, log_stay, log_move)
        changes += _switch_probability(log_alpha[:, t - 1, :n], log_next[:, :n], log_stay,
                                       log_move).sum(1)

    lam = torch.softmax(log_alpha + log_beta, -1)[:, :, :n]  # [M, H, N, K]
    dual = (weight * log_c.sum(1)).sum(1) - price.sum((1, 2))  # D(v)  [M]
    switches = changes * (eps / (n * eps_a)) if eps_a > 0 else torch.zeros_like(changes)
    return lam, dual, switches


def approx_chain_viterbi(log_lik: torch.Tensor, eps: float, sweeps: int = PRICE_SWEEPS,
                         iters: int = SINKHORN_ITERS) -> torch.Tensor:
    """A path of maps [M, H, N]: Hungarian per step on the priced chains' max-marginals.

    The goal prices are the posterior's; each chain's max-marginal at (t, k) is its best path
    through goal k at t (Viterbi forward plus backward); the per-step map maximises their sum.
    """
    m, h, n, k = log_lik.shape
    rows, weight = _rows(log_lik)
    log_stay, log_move = _log_transition(agent_switch_rate(eps, n, k), k)
    price = _fit_prices(rows, weight, log_stay, log_move, sweeps, iters)
    tilted = (rows + price[:, :, None])[:, :, :n]  # the agents' chains only  [M, H, N, K]

    fwd = torch.empty_like(tilted)  # best score of a path ending in (t, k)  [M, H, N, K]
    fwd[:, 0] = tilted[:, 0] - math.log(k)
    for t in range(1, h):
        fwd[:, t] = tilted[:, t] + _max_step(fwd[:, t - 1], log_stay, log_move)[0]
    bwd = torch.zeros_like(tilted)  # best score of the rest of the path from (t, k)
    for t in range(h - 2, -1, -1):
        bwd[:, t] = _max_step(tilted[:, t + 1] + bwd[:, t + 1], log_stay, log_move)[0]
    max_marginal = (fwd + bwd).reshape(m * h, n, k).numpy()

    goals = np.empty((m * h, n), dtype=np.int64)
    for step in range(m * h):  # scipy's assignment is one problem at a time
        agents, goals_step = linear_sum_assignment(max_marginal[step], maximize=True)
        goals[step, agents] = goals_step
    return torch.from_numpy(goals).reshape(m, h, n)


# --- the dispatch ---------------------------------------------------------------------------------

def _checked(log_lik: torch.Tensor, eps: float) -> torch.Tensor:
    if log_lik.dim() != 4:
        raise ValueError(f"log_lik must be [M, H, N, K], got shape {tuple(log_lik.shape)}")
    _, _, n, k = log_lik.shape
    if n > k:
        raise ValueError(f"one goal per agent needs K >= N, got N={n}, K={k}")
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps={eps} is not a probability")
    log_lik = log_lik.double().cpu()
    if not torch.isfinite(log_lik).all():
        raise ValueError("log_lik must be finite")
    return log_lik


def _chunks(m: int, per_episode: int) -> list[slice]:
    """Episode slices that keep one [chunk, H, P]-sized tensor under CHUNK_ELEMENTS."""
    size = max(1, CHUNK_ELEMENTS // max(per_episode, 1))
    return [slice(a, min(a + size, m)) for a in range(0, m, size)]


def chain_posterior(log_lik: torch.Tensor, eps: float,
                    max_exact_maps: int = EXACT_CHAIN_MAPS) -> ChainPosterior:
    """The chain's marginals, log evidence and expected switches for log_lik [M, H, N, K].

    Exact forward-backward when P = K!/(K-N)! <= max_exact_maps, else the priced per-agent
    chains (whose log evidence is the dual D(v), an approximation). Returns float64 lambda.
    """
    log_lik = _checked(log_lik, eps)
    m, h, n, k = log_lik.shape
    exact = math.perm(k, n) <= max_exact_maps
    per_episode = h * (math.perm(k, n) if exact else (n + 1) * k)
    parts = [(exact_chain_posterior if exact else approx_chain_posterior)(log_lik[c], eps)
             for c in _chunks(m, per_episode)]
    lam = torch.cat([part[0] for part in parts])
    log_evidence = float(sum(part[1].sum() for part in parts))
    switches = float(sum(part[2].sum() for part in parts))
    return ChainPosterior(lam, log_evidence, switches)


def chain_viterbi(log_lik: torch.Tensor, eps: float,
                  max_exact_maps: int = EXACT_CHAIN_MAPS) -> torch.Tensor:
    """The most probable path of maps [M, H, N] long: exact up to max_exact_maps maps, else the
    per-step Hungarian on the priced chains' max-marginals (hard-EM's Viterbi variant)."""
    log_lik = _checked(log_lik, eps)
    m, h, n, k = log_lik.shape
    exact = math.perm(k, n) <= max_exact_maps
    per_episode = h * (math.perm(k, n) if exact else (n + 1) * k)
    solve = exact_chain_viterbi if exact else approx_chain_viterbi
    return torch.cat([solve(log_lik[c], eps) for c in _chunks(m, per_episode)])
