"""The chain posterior past the enumeration limit: the stay-or-jump prior read as resets to a
uniform map, so an episode splits into segments between resets, each a static
one-goal-per-agent problem (Sinkhorn for the posterior, linear assignment for the path).

The stay-or-jump prior is also "reset with probability rho = eps P / (P - 1) to a uniform map":

    A(s, s') = (1 - rho) [s' = s] + rho / P.

Between two resets the map is fixed and a priori uniform, so the chain is a change-point model:
forward-backward over the segment boundaries (H (H + 1) / 2 segments) is exact given each
segment's log normaliser and marginals. Past the enumeration limit these come from Sinkhorn,
with the Bethe estimate of the log normaliser. That static step is the only approximation: with
eps = 0 (one segment) the chain is Sinkhorn on the summed log-likelihoods, and the Viterbi path
is exact at any N, since a segment's best map is a linear assignment problem (Hungarian).
Where even the segments are too many (many agents over long episodes), the chain keeps only
the paths with at most one reset (`one_reset_chain_posterior`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.methods.posteriors import assignment_posterior

SINKHORN_ITERS = 30  # at most this many Sinkhorn iterations per segment (warm-started) ...


SINKHORN_TOL = 1e-6  # ... stopping once its log column sums are this close to zero


def log_transition(eps: float, n_states: int) -> tuple[float, float]:
    """(log(1 - eps), log(eps / (S - 1))): staying, and moving to one given other state of S."""
    if n_states == 1:
        return 0.0, -math.inf  # no other state to move to
    log_stay = math.log1p(-eps) if eps < 1.0 else -math.inf
    log_move = math.log(eps) - math.log(n_states - 1) if eps > 0.0 else -math.inf
    return log_stay, log_move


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
    log_stay, log_move = log_transition(eps, p)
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

    Arguments as `segment_chain_posterior`.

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
