"""The temporal posterior of LGA: the assignment as a hidden Markov chain over injective maps.

Model. In episode m at step t, agent i acts a_i^t ~ N(mu_ik^t, Sigma_ik^t) for its goal
k = sigma_t(i), where sigma_t is an injective agent -> goal map (one goal per agent, K >= N, so
there are P = K! / (K - N)! maps). The input is the decoder's emission log-likelihood

    log_lik[m, t, i, k] = log N(a_i^t; mu_ik^t, Sigma_ik^t)      # [M, H, N, K], finite

with NO log theta added: the prior over maps is the chain's own, uniform at the first step
(today's default keeps theta uniform too). lambda is eq. (7)'s posterior with this prior in
place of theta.

Prior ("stay or jump"). sigma_1 is uniform over the P maps and

    p(sigma_t = s' | sigma_{t-1} = s) = A(s, s') = (1 - eps) [s' = s] + eps / (P - 1) [s' != s],

so eps is the switch rate. eps = 0 ties the map over the episode (today's episode-tied
posterior); eps = 1 - 1/P makes A uniform and the steps independent (today's per-step posterior).
A is "identity plus constant", so one step of the chain costs O(P), not O(P^2):
sum_s p(s) A(s, s') = (1 - eps) p(s') + eps / (P - 1) (1 - p(s')), with the mass of the other
maps, 1 - p(s'), computed without cancellation (`_log_others`).

The module, top to bottom: exact forward-backward over the P maps (`exact_chain_posterior`);
eps's M-step (`switch_rate_m_step`); exact Viterbi (`exact_chain_viterbi`); past the
enumeration limit, the same chain as segments between resets, each segment a static problem
solved by Sinkhorn (`segment_chain_posterior`) or, for the path, by linear assignment
(`segment_chain_viterbi`); `chain_posterior` and `chain_viterbi` pick one of the two.
Everything is float64 on the CPU and batched over episodes; the recursions loop over steps.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.methods.posteriors import assignment_posterior, injective_maps

# Exact forward-backward up to this many maps (N = K = 7): today's exact limit too, so eps -> 0
# gives today's posterior wherever that is exact. Measured (benchmarks/estep_chain.py, 3 runs):
# exact costs 0.7-0.8x the segment route at N = K = 6 and 3.7-4.2x at 7 (M = 500), 17-38x at 8.
EXACT_CHAIN_MAPS = 5040
EPS_FLOOR = 1e-6  # the M-step keeps eps here or above: eps = 0 would be a fixed point of EM
CHUNK_ELEMENTS = 2 ** 23  # episodes go in chunks whose largest tensor has at most this many entries
# ... but the one-reset route takes at least this many episodes per chunk: its 2 H - 1 Sinkhorn
# solves per chunk are small batched ops, so at N = K = 50 (8 episodes in 2^23 entries) their
# fixed cost dominated (measured, 32 episodes, one thread: 4.6-5.4 s in chunks of 8, 3.3 s in one)
MIN_ONE_RESET_EPISODES = 32
SINKHORN_ITERS = 30  # at most this many Sinkhorn iterations per segment (warm-started) ...
SINKHORN_TOL = 1e-6  # ... stopping once its log column sums are this close to zero
# Past the enumeration limit, the segment route while an episode's H (H + 1) / 2 segment problems
# of K x K hold at most this many entries (N = K = 8 at H = 25 or 41: 21 k, 55 k), else the
# one-reset route. Measured per E-step of 500 episodes (one thread): N = K = 10 at H = 46
# (108 k entries) 14 s by segments, 4 s with one reset; N = 20 at H = 65, 57 s and ~10 s;
# N = 50 at H = 103, 680 s and 38 s.
MAX_SEGMENT_ENTRIES = 2 ** 16


class ChainPosterior(NamedTuple):
    """The chain E-step's result."""

    lam: torch.Tensor  # [M, H, N, K] marginals p(sigma_t(i) = k | a, o, G)
    log_evidence: float  # sum over episodes of log p(a | o, G)
    expected_switches: float  # sum over episodes and t >= 2 of p(sigma_t != sigma_{t-1} | data)
    episode_evidence: torch.Tensor  # [M] each episode's log p(a | o, G)
    episode_switches: torch.Tensor  # [M] each episode's expected switches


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


def _max_step(delta: torch.Tensor, log_stay: float, log_move: float) -> tuple[torch.Tensor,
                                                                              torch.Tensor]:
    """max_s delta(s) + log A(s, s') for every s' [..., S], and whether staying attains it.

    The best move into s' comes from the best state overall: were that s' itself, moving would
    score log_move <= log_stay (eps <= 1 - 1/P), so staying wins there anyway and the max over
    s != s' (the top two) is not needed. O(S).
    """
    stay = log_stay + delta
    move = log_move + delta.amax(-1, keepdim=True)
    return torch.maximum(stay, move), stay >= move


# --- exact forward-backward over the P maps -------------------------------------------------------

def _map_onehot(n: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The P injective maps [P, N] and their one-hot codes [P, N * K] (float64)."""
    maps = injective_maps(n, k)
    onehot = torch.nn.functional.one_hot(maps, k).reshape(len(maps), n * k).double()
    return maps, onehot


def exact_chain_posterior(log_lik: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor,
                                                                      torch.Tensor]:
    """Forward-backward over all P maps: (lambda [M, H, N, K], log evidence [M], switches [M]).

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods (no theta), K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].

    Returns:
        (lambda [M, H, N, K] marginals p(sigma_t(i) = k | a); log p(a) [M]; expected switches
        [M], summed over t = 2..H).
    """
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

def switch_rate_m_step(expected_switches: float, transitions: int, n_maps: int) -> float:
    """eps = E[#switches] / #transitions (M (H - 1) for M whole episodes of H steps), clamped to
    [EPS_FLOOR, 1 - 1/P].

    The expected complete-data log prior is E[#stays] log(1 - eps) + E[#switches] log(eps/(P-1)),
    maximised at the switch share. The floor keeps EM from locking at eps = 0 (which yields no
    switches, hence eps = 0 again); the cap 1 - 1/P is the uniform transition, past which the
    prior would prefer changing goals. No transitions (H = 1): the floor.

    Args:
        expected_switches: E[#switches] summed over the transitions counted.
        transitions: the number of t-1 -> t transitions (real steps only for ragged episodes).
        n_maps: P, the number of injective maps.

    Returns:
        The new eps in [EPS_FLOOR, 1 - 1/P]; min(EPS_FLOOR, 1 - 1/P) without transitions or
        where P leaves no room.
    """
    cap = 1.0 - 1.0 / n_maps
    if transitions < 1 or cap <= EPS_FLOOR:
        return min(EPS_FLOOR, cap)
    return min(max(expected_switches / transitions, EPS_FLOOR), cap)


# --- exact Viterbi --------------------------------------------------------------------------------

def exact_chain_viterbi(log_lik: torch.Tensor, eps: float) -> torch.Tensor:
    """The most probable path of maps argmax p(sigma_1..H | a), exact  [M, H, N] long.

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods (no theta), K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].

    Returns:
        [M, H, N] long: each step's map, agent i's goal at [m, t, i].
    """
    m, h, n, k = log_lik.shape
    maps, onehot = _map_onehot(n, k)
    p = len(maps)
    log_stay, log_move = _log_transition(eps, p)
    score = log_lik.reshape(m, h, n * k) @ onehot.T  # [M, H, P]

    delta = score[:, 0] - math.log(p)  # best log p(a_1..t, a path ending in s)  [M, P]
    stayed = torch.ones(m, h, p, dtype=torch.bool)  # did the best path into (t, s) stay?
    came_from = torch.zeros(m, h, dtype=torch.long)  # else it moved from the best state at t - 1
    for t in range(1, h):
        came_from[:, t] = delta.argmax(-1)
        best, stayed[:, t] = _max_step(delta, log_stay, log_move)
        delta = score[:, t] + best

    state = torch.empty(m, h, dtype=torch.long)  # [M, H]
    state[:, h - 1] = delta.argmax(-1)
    for t in range(h - 1, 0, -1):
        s = state[:, t]
        stay = stayed[:, t].gather(1, s[:, None])[:, 0]
        state[:, t - 1] = torch.where(stay, s, came_from[:, t])
    return maps[state]  # [M, H, N]


def chain_log_joint(log_lik: torch.Tensor, eps: float, paths: torch.Tensor) -> torch.Tensor:
    """log p(a, sigma_1..H) of given paths of injective maps [M, H, N] under the chain  [M].

    Args:
        log_lik: [M, H, N, K] emission log-likelihoods.
        eps: the switch rate per step.
        paths: [M, H, N] long, each step an injective map (not checked).

    Returns:
        [M]: emissions of the path, the transitions' log prior, and the uniform start -log P.
    """
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    log_stay, log_move = _log_transition(eps, p)
    emission = log_lik.gather(3, paths[..., None])[..., 0].sum((1, 2))  # [M]
    stays = (paths[:, 1:] == paths[:, :-1]).all(-1)  # [M, H - 1]
    transition = torch.where(stays, log_stay, log_move).sum(1) if h > 1 else 0.0
    return emission + transition - math.log(p)


# --- past the enumeration limit: the same chain as segments between resets ---------------------
#
# The stay-or-jump prior is also "reset with probability rho = eps P / (P - 1) to a uniform map":
#
#     A(s, s') = (1 - rho) [s' = s] + rho / P.
#
# Between two resets the map is fixed and a priori uniform, so the chain is a change-point model:
# an episode splits into segments [a, b], each a static one-goal-per-agent problem on its summed
# log-likelihoods, and forward-backward over the segment boundaries (H (H + 1) / 2 segments) is
# exact given each segment's log normaliser and marginals. Past the enumeration limit these come
# from Sinkhorn, as in today's `sinkhorn_posterior`, with the Bethe estimate of the log
# normaliser. That static step is the only approximation: with eps = 0 (one segment) the chain is
# Sinkhorn on the summed log-likelihoods, and the Viterbi path is exact at any N, since a
# segment's best map is a linear assignment problem (Hungarian).

def _reset_weights(seg_log_z: torch.Tensor, eps: float, p: int) -> torch.Tensor:
    """log weight of segment [a, b] as one piece of the path  [M, H, H] (a > b: -inf).

    A segment starts with a reset (rho; at a = 0, the uniform start), keeps its map for b - a
    steps (1 - rho each) and contributes log p(a_a..b | reset at a) = seg_log_z[:, a, b].
    """
    h = seg_log_z.shape[1]
    rho = min(eps * p / (p - 1), 1.0) if p > 1 else 0.0  # rho <= 1 for eps <= 1 - 1/P
    log_rho = math.log(rho) if rho > 0 else -math.inf
    log_keep = math.log1p(-rho) if rho < 1 else -math.inf
    start = torch.arange(h, dtype=seg_log_z.dtype)
    length = start[None, :] - start[:, None]  # b - a  [H, H]
    keep = torch.where(length > 0, length * log_keep, 0.0)  # (1 - rho)^(b - a); 0 ** 0 = 1
    reset = torch.full((h, 1), log_rho, dtype=seg_log_z.dtype)  # [H, 1]
    reset[0] = 0.0
    return torch.where(length >= 0, seg_log_z + reset + keep, -math.inf)


def _segments_forward_backward(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor,
                                                               torch.Tensor]:
    """Forward-backward over the segment boundaries, from the segment weights [M, H, H].

    log_f[:, b] = log p(a_1..b, a reset at b + 1) and log_g[:, a] = log p(a_a+1..H | a reset at
    a + 1), both [M, H + 1], and log p(a) [M].
    """
    m, h, _ = weight.shape
    log_f = torch.zeros(m, h + 1, dtype=weight.dtype)
    for b in range(h):
        log_f[:, b + 1] = torch.logsumexp(log_f[:, : b + 1] + weight[:, : b + 1, b], 1)
    log_g = torch.zeros(m, h + 1, dtype=weight.dtype)
    for a in range(h - 1, -1, -1):
        log_g[:, a] = torch.logsumexp(weight[:, a, a:] + log_g[:, a + 1:], 1)
    return log_f, log_g, log_f[:, h]


def _segment_switches(log_f: torch.Tensor, log_g: torch.Tensor, weight: torch.Tensor,
                      seg_log_z: torch.Tensor, p: int) -> torch.Tensor:
    """Expected switches [M]: sum over t of p(sigma_t != sigma_t-1 | data).

    A switch at t needs adjacent pieces [a, t-1], [t, b] whose maps differ. Their maps are
    independent and uniform a priori, so they agree with probability
    Z_ab / (P Z_a,t-1 Z_tb) (Z: a segment's evidence) and
    p(switch at t) = sum_ab p(pieces [a, t-1], [t, b]) (1 - that), summed directly rather than
    as p(reset) minus the resets that keep the map, which cancels when switches are rare.
    """
    m, h, _ = weight.shape
    switches = torch.zeros(m, dtype=weight.dtype)
    log_evidence = log_f[:, h]
    for t in range(1, h):
        log_pair = (log_f[:, :t, None] + weight[:, :t, t - 1, None] + weight[:, None, t, t:]
                    + log_g[:, None, t + 1:] - log_evidence[:, None, None])  # [M, a, b]
        log_same = (seg_log_z[:, :t, t:] - seg_log_z[:, :t, t - 1, None]
                    - seg_log_z[:, None, t, t:] - math.log(p)).clamp_max(0.0)
        differ = -torch.expm1(log_same)  # 1 - p(same map), accurate when it is small
        switches += (torch.exp(log_pair) * differ).sum((1, 2))
    return switches


def _segment_sums(cum: torch.Tensor, b: int) -> torch.Tensor:
    """Summed log-likelihoods of the segments [a, b] for a = 0..b  [M, b + 1, N, K].

    cum [M, H + 1, N, K] holds the cumulative sums with a leading zero step.
    """
    return cum[:, b + 1, None] - cum[:, : b + 1]


def _sinkhorn_log(log_a: torch.Tensor, price: torch.Tensor, iters: int,
                  tol: float) -> torch.Tensor:
    """Sinkhorn on square log_a [B, K, K] in log space from column prices [B, K] -> prices.

    Each problem stops once its log column sums are within tol of zero, and is then set aside,
    so a result does not depend on the rest of the batch.
    """
    price = price.clone()
    live = torch.arange(len(log_a))  # the problems still iterating, and their slices:
    live_a, live_price = log_a, price  # [L, K, K], [L, K]
    for _ in range(iters):
        log_g = live_a + live_price[:, None, :]
        log_g = log_g - torch.logsumexp(log_g, 2, keepdim=True)  # rows sum to one
        log_col = torch.logsumexp(log_g, 1)  # log column sums  [L, K]
        done = log_col.abs().amax(1) <= tol  # [L]
        live_price = torch.where(done[:, None], live_price, live_price - log_col)
        if done.any():
            price[live[done]] = live_price[done]
            live, live_a, live_price = live[~done], live_a[~done], live_price[~done]
            if len(live) == 0:
                break
    price[live] = live_price
    return price


def _sinkhorn_scaled(log_a: torch.Tensor, price: torch.Tensor, iters: int,
                     tol: float) -> torch.Tensor:
    """The same iterations as `_sinkhorn_log`, on g = exp(log_a + price) with its rows
    normalised once, by column scalings c [B, K] (two batched mat-vecs, no exp or log, per
    iteration): the matrix at prices price + log c is g diag(c) with its rows normalised.

    Returns price + log c; a problem whose column underflowed in g comes back non-finite.
    """
    log_g = log_a + price[:, None, :]
    g = torch.exp(log_g - torch.logsumexp(log_g, 2, keepdim=True))  # [B, K, K]
    scale = torch.ones_like(price)  # c  [B, K]
    live = torch.arange(len(g))
    live_g, live_scale = g, scale
    for _ in range(iters):
        row = torch.bmm(live_g, live_scale[:, :, None])[..., 0]  # sum_k g_ik c_k  [L, K]
        col = torch.bmm((1 / row)[:, None, :], live_g)[:, 0] * live_scale  # column sums  [L, K]
        done = (col - 1).abs().amax(1) <= tol  # [L]
        live_scale = torch.where(done[:, None], live_scale, live_scale / col)
        if done.any():
            scale[live[done]] = live_scale[done]
            live, live_g, live_scale = live[~done], live_g[~done], live_scale[~done]
            if len(live) == 0:
                break
    scale[live] = live_scale
    return price + torch.log(scale)


def _sinkhorn_bethe(log_a: torch.Tensor, price: torch.Tensor, iters: int,
                    tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Sinkhorn on square log_a [B, K, K] from column prices [B, K] (warm start).

    Iterates on scaled matrices (`_sinkhorn_scaled`), or in log space where a column underflows.
    Returns the prices [B, K] and the Bethe estimate of log perm(exp(log_a)) [B] at the
    Sinkhorn matrix gamma: sum_i log sum_k a_ik e^v_k - sum_k v_k (an upper bound for any v)
    plus sum_ik (1 - gamma_ik) log(1 - gamma_ik).
    """
    fitted = _sinkhorn_scaled(log_a, price, iters, tol)
    bad = ~torch.isfinite(fitted).all(1)  # [B]
    if bad.any():
        fitted[bad] = _sinkhorn_log(log_a[bad], price[bad], iters, tol)
    log_row = torch.logsumexp(log_a + fitted[:, None, :], 2)  # [B, K]
    gamma = torch.exp(log_a + fitted[:, None, :] - log_row[..., None])  # [B, K, K]
    bethe = torch.special.xlogy(1 - gamma, (1 - gamma).clamp_min(0)).sum((1, 2))
    return fitted, log_row.sum(1) - fitted.sum(1) + bethe


def segment_chain_posterior(log_lik: torch.Tensor, eps: float, iters: int = SINKHORN_ITERS,
                            tol: float = SINKHORN_TOL, exact_segments: bool = False
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The chain by forward-backward over segments: (lambda [M, H, N, K], log evidence [M],
    switches [M]).

    Each segment's static posterior is Sinkhorn's (rows sum to one; columns to one, or at most
    one for K > N, within tol), or, with exact_segments, enumeration over the P maps, which
    makes the whole exact (O(H^2 P): for checking the recursion, not for speed).

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods (no theta), K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].
        iters: at most this many Sinkhorn iterations per segment.
        tol: Sinkhorn stops once its log column sums are this close to zero.
        exact_segments: enumerate the P maps per segment instead (exact; for checks, slow).

    Returns:
        (lambda [M, H, N, K]; log evidence [M], the Bethe estimate unless exact_segments;
        expected switches [M]).
    """
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    cum = torch.cat([torch.zeros_like(log_lik[:, :1]), log_lik.cumsum(1)], 1)  # [M, H + 1, N, K]
    free = torch.zeros(m, h, k - n, k, dtype=log_lik.dtype)  # K - N free slots: rows of zeros
    seg_log_z = torch.full((m, h, h), -math.inf, dtype=log_lik.dtype)  # [M, a, b]
    prices = torch.zeros(m, h, h, k, dtype=log_lik.dtype)  # Sinkhorn's column prices [M, a, b, K]
    for b in range(h):  # segments ending at b, warm-started from those ending at b - 1
        total = _segment_sums(cum, b)  # [M, b + 1, N, K]
        if exact_segments:
            _, log_z = assignment_posterior(total.reshape(-1, n, k))
            seg_log_z[:, : b + 1, b] = log_z.view(m, b + 1) - math.log(p)
            continue
        square = torch.cat([total, free[:, : b + 1]], 2).reshape(-1, k, k)  # [M (b + 1), K, K]
        start = prices[:, : b + 1, max(b - 1, 0)].clone()
        start[:, b] = 0.0
        price, log_perm = _sinkhorn_bethe(square, start.reshape(-1, k), iters, tol)
        prices[:, : b + 1, b] = price.view(m, b + 1, k)
        # sum over injective maps = perm(padded) / (K - N)!, and P (K - N)! = K!
        seg_log_z[:, : b + 1, b] = log_perm.view(m, b + 1) - math.lgamma(k + 1)

    weight = _reset_weights(seg_log_z, eps, p)  # [M, a, b]
    log_f, log_g, log_evidence = _segments_forward_backward(weight)
    piece = torch.exp(log_f[:, :h, None] + weight + log_g[:, None, 1:]
                      - log_evidence[:, None, None])  # p(segment [a, b] is a piece)  [M, a, b]

    lam = torch.zeros_like(log_lik)  # [M, H, N, K]
    for b in range(h):  # lambda_t = sum over pieces [a, b] with a <= t <= b of p(piece) gamma_ab
        total = _segment_sums(cum, b)
        if exact_segments:
            gamma = assignment_posterior(total.reshape(-1, n, k))[0].view(m, b + 1, n, k)
        else:
            gamma = torch.softmax(total + prices[:, : b + 1, b, None], -1)  # [M, b + 1, N, K]
        lam[:, : b + 1] += (piece[:, : b + 1, b, None, None] * gamma).cumsum(1)

    switches = _segment_switches(log_f, log_g, weight, seg_log_z, p)
    return lam, log_evidence, switches


def segment_chain_viterbi(log_lik: torch.Tensor, eps: float) -> torch.Tensor:
    """The most probable path of maps [M, H, N], exact at any N: dynamic programming over
    segments, each with its best map by linear assignment (Hungarian).

    A path is a sequence of maximal runs; scoring any split into runs as if every boundary were a
    switch never scores a path above its true value (for eps <= 1 - 1/P), so the best split is
    the best path.

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods (no theta), K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].

    Returns:
        [M, H, N] long goal indices per step (O(M H^2) linear assignments: slow, but exact).
    """
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    log_stay, log_move = _log_transition(eps, p)
    cum = torch.cat([torch.zeros_like(log_lik[:, :1]), log_lik.cumsum(1)], 1).numpy()
    best = np.full((m, h, h), -np.inf)  # best summed score of one map on [a, b]  [M, a, b]
    for e in range(m):  # scipy solves one assignment at a time
        for b in range(h):
            for a in range(b + 1):
                total = cum[e, b + 1] - cum[e, a]  # [N, K]
                agents, goals = linear_sum_assignment(total, maximize=True)
                best[e, a, b] = total[agents, goals].sum()
    start = np.arange(h)
    length = start[None, :] - start[:, None]
    with np.errstate(invalid="ignore"):
        keep = np.where(length > 0, length * log_stay, 0.0)
    weight = np.where(length >= 0, best + keep + np.where(start > 0, log_move, -math.log(p))[:, None],
                      -np.inf)  # [M, a, b]

    value = np.zeros((m, h + 1))  # best log p(a_1..b, path) with a run ending at b
    cut = np.zeros((m, h), dtype=np.int64)  # where that last run starts
    for b in range(h):
        total = value[:, : b + 1] + weight[:, : b + 1, b]  # [M, b + 1]
        cut[:, b], value[:, b + 1] = total.argmax(1), total.max(1)

    goals = np.empty((m, h, n), dtype=np.int64)
    for e in range(m):
        b = h - 1
        while b >= 0:
            a = int(cut[e, b])
            agents, goal = linear_sum_assignment(cum[e, b + 1] - cum[e, a], maximize=True)
            goals[e, a: b + 1][:, agents] = goal
            b = a - 1
    return torch.from_numpy(goals)


# --- many agents: the chain with at most one reset per episode ------------------------------------
#
# The segment route solves a Sinkhorn problem for every one of the H (H + 1) / 2 segments of an
# episode: at N = K = 50 and H = 103 (the scaled arena) that is 680 s per E-step for 500
# episodes (measured, benchmarks/estep_chain.py). Keeping only the paths with at most one reset
# after the first step needs the H prefixes [0, b] and the H suffixes [a, H - 1], 2 H - 1
# segments, each warm-started from its neighbour. This is a truncation of the prior: the
# posterior is the chain's restricted to those paths (exact when H <= 2, and with
# exact_segments), and the log evidence a lower bound on the chain's (the dropped paths count
# zero). On static data EM drives eps toward its floor, where paths with two resets have prior
# weight ~ (eps H)^2 / 2 (1e-2 at eps = 1e-3, H = 103); data whose goals switch more than once
# per episode need the segment route.

def _prefix_suffix_segments(log_lik: torch.Tensor, iters: int, tol: float, exact_segments: bool
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Static posteriors of every prefix [0, b] and suffix [a, H - 1]: (log Z of prefixes
    [M, H] (index b), of suffixes [M, H] (index a), gamma of prefixes [M, H, N, K], of suffixes
    [M, H, N, K]); log Z as in segment_chain_posterior (the mean over the P maps).
    """
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    free = torch.zeros(m, k - n, k, dtype=log_lik.dtype)
    out_z = [torch.empty(m, h, dtype=log_lik.dtype) for _ in range(2)]
    out_gamma = [torch.empty_like(log_lik) for _ in range(2)]
    for side, (z, gamma) in enumerate(zip(out_z, out_gamma, strict=True)):
        total = torch.zeros(m, n, k, dtype=log_lik.dtype)
        price = torch.zeros(m, k, dtype=log_lik.dtype)
        for j in (range(h) if side == 0 else range(h - 1, -1, -1)):  # grow the segment a step
            total = total + log_lik[:, j]
            if exact_segments:
                gamma[:, j], log_z = assignment_posterior(total)
                z[:, j] = log_z - math.log(p)
                continue
            price, log_perm = _sinkhorn_bethe(torch.cat([total, free], 1), price, iters, tol)
            z[:, j] = log_perm - math.lgamma(k + 1)
            gamma[:, j] = torch.softmax(total + price[:, None, :], -1)
    return out_z[0], out_z[1], out_gamma[0], out_gamma[1]


def one_reset_chain_posterior(log_lik: torch.Tensor, eps: float, iters: int = SINKHORN_ITERS,
                              tol: float = SINKHORN_TOL, exact_segments: bool = False
                              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The chain restricted to paths with at most one reset after the first step:
    (lambda [M, H, N, K], log evidence [M] (a lower bound on the chain's), switches [M]).

    The path is either one piece [0, H - 1] or two, [0, a - 1] and [a, H - 1] for 1 <= a < H,
    weighted as in `_reset_weights` (H - 2 keeps and a reset for two pieces, H - 1 keeps for
    one); lambda_t mixes the pieces' static posteriors. O(H) Sinkhorn problems per episode.

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods (no theta), K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].
        iters: at most this many Sinkhorn iterations per segment.
        tol: Sinkhorn stops once its log column sums are this close to zero.
        exact_segments: enumerate the P maps per segment instead (exact; for checks, slow).

    Returns:
        (lambda [M, H, N, K]; log evidence [M], a lower bound on the chain's; expected
        switches [M], at most one per episode).
    """
    m, h, n, k = log_lik.shape
    p = math.perm(k, n)
    pre_z, suf_z, pre_gamma, suf_gamma = _prefix_suffix_segments(log_lik, iters, tol, exact_segments)
    rho = min(eps * p / (p - 1), 1.0) if p > 1 else 0.0
    log_rho = math.log(rho) if rho > 0 else -math.inf
    log_keep = math.log1p(-rho) if rho < 1 else -math.inf
    whole = pre_z[:, h - 1] + ((h - 1) * log_keep if h > 1 else 0.0)  # one piece  [M]
    split = pre_z[:, : h - 1] + suf_z[:, 1:] + log_rho + ((h - 2) * log_keep if h > 2 else 0.0)  # [M, H-1]
    log_evidence = torch.logsumexp(torch.cat([whole[:, None], split], 1), 1)  # [M]
    p_whole = torch.exp(whole - log_evidence)  # [M]
    p_split = torch.exp(split - log_evidence[:, None])  # reset at a = 1..H-1  [M, H-1]

    # lambda_t = p(one piece) gamma_whole + sum_{a > t} p_a gamma_[0, a-1]
    #            + sum_{1 <= a <= t} p_a gamma_[a, H-1], accumulated in place in the gammas' memory
    whole_gamma = p_whole[:, None, None] * pre_gamma[:, h - 1]  # [M, N, K]
    before = pre_gamma  # [M, H, N, K]: p_a gamma_[0, a-1] at a - 1, then summed over a > t
    before[:, : h - 1] *= p_split[..., None, None]
    before[:, h - 1] = 0.0
    after = suf_gamma  # p_a gamma_[a, H-1] at a, then summed over 1 <= a <= t
    after[:, 1:] *= p_split[..., None, None]
    after[:, 0] = 0.0
    after.cumsum_(1)
    for t in range(h - 2, -1, -1):
        before[:, t] += before[:, t + 1]
    lam = before.add_(after).add_(whole_gamma[:, None])

    # a reset at a switches unless both pieces take the same map: p(same) = Z_whole / (P Z_pre Z_suf)
    log_same = (pre_z[:, h - 1, None] - pre_z[:, : h - 1] - suf_z[:, 1:] - math.log(p)).clamp_max(0.0)
    switches = (p_split * -torch.expm1(log_same)).sum(1)
    return lam, log_evidence, switches


# --- the dispatch ---------------------------------------------------------------------------------

def _checked(log_lik: torch.Tensor, eps: float) -> torch.Tensor:
    """log_lik on the CPU (its dtype kept: chain_posterior converts chunk by chunk), after
    checking its shape, finiteness and eps's range.
    """
    if log_lik.dim() != 4:
        raise ValueError(f"log_lik must be [M, H, N, K], got shape {tuple(log_lik.shape)}")
    _, _, n, k = log_lik.shape
    if n > k:
        raise ValueError(f"one goal per agent needs K >= N, got N={n}, K={k}")
    cap = 1.0 - 1.0 / math.perm(k, n)
    if not 0.0 <= eps <= cap:
        raise ValueError(f"eps={eps} outside [0, 1 - 1/P] = [0, {cap}]")
    log_lik = log_lik.cpu()
    # min and max are finite exactly when every entry is (NaN propagates into both); two
    # reductions, 20x faster than isfinite().all() on a many-agent E-step's tensor
    if log_lik.numel() and not all(math.isfinite(float(v)) for v in (log_lik.amax(), log_lik.amin())):
        raise ValueError("log_lik must be finite")
    return log_lik


def _chunks(m: int, per_episode: int, least: int = 1) -> list[slice]:
    """Episode slices whose largest working tensor stays under CHUNK_ELEMENTS entries (but
    holding at least `least` episodes).
    """
    size = max(least, CHUNK_ELEMENTS // max(per_episode, 1))
    return [slice(a, min(a + size, m)) for a in range(0, m, size)]


def _working_size(h: int, n: int, k: int, exact: bool) -> int:
    """Entries per episode of the largest tensor: [H, P] exact, [H, H, K] or [H, K, K] otherwise."""
    return h * math.perm(k, n) if exact else h * k * max(h, k)


def chain_route(h: int, n: int, k: int, max_exact_maps: int = EXACT_CHAIN_MAPS,
                max_segment_entries: int = MAX_SEGMENT_ENTRIES) -> str:
    """Which route `chain_posterior` takes for episodes of H steps, N agents and K goals:
    'exact' (P <= max_exact_maps maps), 'segment' (the H (H + 1) / 2 segments' K x K Sinkhorn
    problems hold at most max_segment_entries entries per episode) or 'one-reset'.

    Args:
        h: H steps per episode.
        n: N agents.
        k: K goals.
        max_exact_maps: the most maps enumerated exactly.
        max_segment_entries: the most H (H + 1) / 2 K^2 entries the segment route may take.

    Returns:
        "exact", "segment" or "one-reset".
    """
    if math.perm(k, n) <= max_exact_maps:
        return "exact"
    return "segment" if h * (h + 1) // 2 * k * k <= max_segment_entries else "one-reset"


def chain_posterior(log_lik: torch.Tensor, eps: float, max_exact_maps: int = EXACT_CHAIN_MAPS,
                    max_segment_entries: int = MAX_SEGMENT_ENTRIES,
                    dtype: torch.dtype = torch.float64) -> ChainPosterior:
    """The chain's marginals, log evidence and expected switches for log_lik [M, H, N, K].

    Exact forward-backward over the maps when P = K!/(K-N)! <= max_exact_maps; otherwise the
    segment recursion with Sinkhorn segments, whose log evidence is then an estimate (a lower
    bound once Sinkhorn has converged: the Bethe permanent is one, Gurvits 2011); and where even
    that is too large (`chain_route`: many agents over long episodes), the chain with at most one
    reset per episode (`one_reset_chain_posterior`). Requires 0 <= eps <= 1 - 1/P. Each chunk
    of episodes is computed in float64 (no whole float64 copy of log_lik is made, and lambda is
    stored in `dtype`: at N = K = 20 and 500 episodes each whole copy is 104 MB).

    Args:
        log_lik: [M, H, N, K] emission log-likelihoods (any dtype or device; computed in float64
            on the CPU), finite, K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].
        max_exact_maps: the most maps for the exact route.
        max_segment_entries: the most entries for the segment route (chain_route).
        dtype: lambda's dtype (float64 unless asked; float32 is the float64 result rounded).

    Returns:
        ChainPosterior: lambda [M, H, N, K] in `dtype` on the CPU, the log evidence and the
        expected switches, each summed over episodes (floats) and per episode ([M] float64).

    Raises:
        ValueError: log_lik not 4-D or not finite, K < N, or eps out of range.
    """
    log_lik = _checked(log_lik, eps)
    m, h, n, k = log_lik.shape
    route = chain_route(h, n, k, max_exact_maps, max_segment_entries)
    exact = route == "exact"
    solve = {"exact": exact_chain_posterior, "segment": segment_chain_posterior,
             "one-reset": one_reset_chain_posterior}[route]
    size = h * n * k * 4 if route == "one-reset" else _working_size(h, n, k, exact)
    lam = torch.empty(log_lik.shape, dtype=dtype)  # [M, H, N, K], filled chunk by chunk
    episode_evidence = torch.empty(m, dtype=torch.float64)  # [M]
    episode_switches = torch.empty(m, dtype=torch.float64)  # [M]
    log_evidence = switches = 0.0
    for c in _chunks(m, size, MIN_ONE_RESET_EPISODES if route == "one-reset" else 1):
        lam[c], episode_evidence[c], episode_switches[c] = solve(log_lik[c].double(), eps)
        log_evidence += float(episode_evidence[c].sum())
        switches += float(episode_switches[c].sum())
    return ChainPosterior(lam, log_evidence, switches, episode_evidence, episode_switches)


def chain_viterbi(log_lik: torch.Tensor, eps: float,
                  max_exact_maps: int = EXACT_CHAIN_MAPS) -> torch.Tensor:
    """The most probable path of maps [M, H, N] long (hard-EM's Viterbi variant), exact at any N:
    over the maps up to max_exact_maps of them, else over segments with Hungarian per segment.

    Args:
        log_lik: [M, H, N, K] emission log-likelihoods (computed in float64 on the CPU),
            finite, K >= N.
        eps: the switch rate per step, in [0, 1 - 1/P].
        max_exact_maps: the most maps for the exact route.

    Returns:
        [M, H, N] long goal indices on the CPU.

    Raises:
        ValueError: as chain_posterior.
    """
    log_lik = _checked(log_lik, eps)
    m, h, n, k = log_lik.shape
    exact = math.perm(k, n) <= max_exact_maps
    solve = exact_chain_viterbi if exact else segment_chain_viterbi
    return torch.cat([solve(log_lik[c].double(), eps) for c in _chunks(m, _working_size(h, n, k, exact))])
