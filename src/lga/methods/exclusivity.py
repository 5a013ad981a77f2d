"""The exclusivity prior over joint agent -> goal maps, and its M-step.

A joint map z in [K]^N gives agent i the goal z_i; C(z) = sum_k n_k (n_k - 1) / 2 counts the pairs
of agents that share a goal (n_k agents on goal k). The prior

    pi_beta(z) = exp(-beta C(z)) / Z(beta)

is uniform over all K^N maps at beta = 0 (goals shared freely), and as beta grows it concentrates
on the maps with the fewest shared pairs: the injective maps where K >= N (beta -> infinity is
the one-goal-per-agent constraint), the balanced ones where K < N. The chain over joint maps
(lga.methods.joint_chain) draws its first map and every jump target from pi_beta, and EM
learns beta from how often the posterior puts agents on one goal.

log Z(beta) and E_beta[C] come from a dynamic programme over goal counts (no enumeration, any N
and K): Z(beta) = N! [x^N] g(x)^K with g(x) = sum_a exp(-beta a (a - 1) / 2) x^a / a!, the
exponential generating function of one goal's agents, and by symmetry
E_beta[C] = K sum_a p(n_1 = a) a (a - 1) / 2.
"""

from __future__ import annotations

import itertools
import math

import torch

# beta's upper end, where it starts: one shared pair then costs 30 nats at the first step and at a
# jump, so the first E-steps keep one goal per agent (K >= N) as the constrained chain does, which
# breaks the symmetry between agents that an untrained decoder cannot; EM lowers it where the data
# share goals. At the cap with K >= N the chain is the one-goal-per-agent chain
# (lga.methods.chain) up to exp(-30) of prior mass.
EXCLUSIVITY_CAP = 30.0
BISECTION_STEPS = 60  # beta's M-step halves [0, cap] this many times


def joint_maps(n: int, k: int) -> torch.Tensor:
    """Every map from N agents to K goals  [K^N, N] long, in itertools.product order."""
    return torch.tensor(list(itertools.product(range(k), repeat=n)), dtype=torch.long).view(-1, n)


def shared_pairs(maps: torch.Tensor, k: int) -> torch.Tensor:
    """C(z) for maps [S, N]  [S] float64: the pairs of agents on one goal."""
    counts = torch.nn.functional.one_hot(maps, k).sum(-2).double()  # [S, K]
    return (counts * (counts - 1) / 2).sum(-1)


def _log_goal_series(beta: float, n: int) -> torch.Tensor:
    """log of g's coefficients exp(-beta a (a - 1) / 2) / a!, a = 0..N  [N + 1] float64."""
    a = torch.arange(n + 1, dtype=torch.float64)
    return -beta * a * (a - 1) / 2 - torch.lgamma(a + 1)


def _log_multiply(f: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """log of the product of two series truncated at degree N, from their logs [N + 1] each."""
    n = len(f) - 1
    m = torch.arange(n + 1)
    shift = m[:, None] - m[None, :]  # [m, a]: f's degree m - a
    terms = torch.where(shift >= 0, f[shift.clamp_min(0)] + g[None, :], -math.inf)
    return torch.logsumexp(terms, 1)


def _log_power(g: torch.Tensor, power: int) -> torch.Tensor:
    """log of g^power's coefficients (power >= 0), by repeated squaring."""
    out = torch.full_like(g, -math.inf)
    out[0] = 0.0
    base = g
    while power:
        if power & 1:
            out = _log_multiply(out, base)
        base = _log_multiply(base, base)
        power >>= 1
    return out


def log_partition(beta: float, n: int, k: int) -> float:
    """log Z(beta) = log sum_z exp(-beta C(z)) over the K^N maps (K^N = N log K at beta = 0)."""
    series = _log_power(_log_goal_series(beta, n), k)
    return float(series[n] + math.lgamma(n + 1))


def expected_shared_pairs(beta: float, n: int, k: int) -> float:
    """E_beta[C] under pi_beta: K sum_a p(n_1 = a) a (a - 1) / 2 (C(N, 2) / K at beta = 0)."""
    if k == 1:
        return n * (n - 1) / 2
    g = _log_goal_series(beta, n)
    rest = _log_power(g, k - 1)  # the other K - 1 goals  [N + 1]
    a = torch.arange(n + 1, dtype=torch.float64)
    # p(n_1 = a) ∝ N! g_a rest_{N - a}: goal 1's a agents, the others' N - a  [N + 1]
    log_p = g + rest.flip(0)
    p = torch.softmax(log_p, 0)
    return float(k * (p * a * (a - 1) / 2).sum())


def least_shared_pairs(n: int, k: int) -> float:
    """The fewest shared pairs of any map: those of a balanced one (0 for K >= N)."""
    q, r = divmod(n, k)
    return r * (q + 1) * q / 2 + (k - r) * q * (q - 1) / 2


def log_prior(beta: float, maps: torch.Tensor, k: int) -> torch.Tensor:
    """log pi_beta(z) of maps [S, N]  [S] float64."""
    n = maps.shape[-1]
    return -beta * shared_pairs(maps, k) - log_partition(beta, n, k)


def exclusivity_m_step(mean_pairs: float, n: int, k: int, cap: float = EXCLUSIVITY_CAP) -> float:
    """beta's M-step by moment matching: the beta in [0, cap] with E_beta[C] = mean_pairs, the
    posterior's mean C over the maps drawn from the prior (each episode's first map and every
    jump target).

    The expected complete-data log prior sum_draws -beta C(z) - log Z(beta) is concave in beta
    with derivative E_beta[C] - mean C, so the moment match maximises it. (A jump's target is
    drawn from pi_beta without its source state, pi(s') / (1 - pi(s)); the (1 - pi(s)) factor is
    left out of the M-step, an approximation by at most the largest pi.) E_beta[C] falls as beta
    grows (its derivative is -Var C), so bisection finds it; a mean at or below E_cap[C] gives
    the cap, one at or above the uniform prior's gives 0.

    Args:
        mean_pairs: the posterior's expected C per draw from the prior.
        n: N agents.
        k: K goals.
        cap: beta's upper end.

    Returns:
        beta in [0, cap].
    """
    if not math.isfinite(mean_pairs) or mean_pairs <= expected_shared_pairs(cap, n, k):
        return cap
    if mean_pairs >= expected_shared_pairs(0.0, n, k):
        return 0.0
    low, high = 0.0, cap
    for _ in range(BISECTION_STEPS):
        mid = (low + high) / 2
        if expected_shared_pairs(mid, n, k) > mean_pairs:
            low = mid
        else:
            high = mid
    return (low + high) / 2
