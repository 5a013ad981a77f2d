"""The temporal posterior of LGA: the assignment as a hidden Markov chain over injective maps.

Model. In episode m at step t, agent i acts a_i^t ~ N(mu_ik^t, Sigma_ik^t) for its goal
k = sigma_t(i), where sigma_t is an injective agent -> goal map (one goal per agent, K >= N, so
there are P = K! / (K - N)! maps). The input is the decoder's emission log-likelihood

    log_lik[m, t, i, k] = log N(a_i^t; mu_ik^t, Sigma_ik^t)      # [M, H, N, K], finite

with NO log theta added: the prior over maps is the chain's own, uniform at the first step
(theta is uniform in every preset). lambda is eq. (7)'s posterior with this prior in
place of theta.

Prior ("stay or jump"). sigma_1 is uniform over the P maps and

    p(sigma_t = s' | sigma_{t-1} = s) = A(s, s') = (1 - eps) [s' = s] + eps / (P - 1) [s' != s],

so eps is the switch rate. eps = 0 ties the map over the episode (the episode-tied
posterior); eps = 1 - 1/P makes A uniform and the steps independent (the per-step posterior).
A is "identity plus constant", so one step of the chain costs O(P), not O(P^2):
sum_s p(s) A(s, s') = (1 - eps) p(s') + eps / (P - 1) (1 - p(s')), with the mass of the other
maps, 1 - p(s'), computed without cancellation (`_log_others`).

The module, top to bottom: exact forward-backward over the P maps (`exact_chain_posterior`);
eps's M-step (`switch_rate_m_step`); exact Viterbi (`exact_chain_viterbi`); and the dispatch,
`chain_posterior` and `chain_viterbi`, which past the enumeration limit take the same chain as
segments between resets (lga.methods.segments).
Everything is float64 on the CPU and batched over episodes; the recursions loop over steps.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from lga.methods.posteriors import injective_maps
from lga.methods.segments import (
    log_transition,
    one_reset_chain_posterior,
    segment_chain_posterior,
    segment_chain_viterbi,
)

# Exact forward-backward up to this many maps (N = K = 7), the exact limit of the static
# posteriors too, so eps -> 0 gives the episode-tied posterior wherever that is exact; beyond,
# the segment route is cheaper (benchmarks/estep_chain.py).
EXACT_CHAIN_MAPS = 5040


EPS_FLOOR = 1e-6  # the M-step keeps eps here or above: eps = 0 would be a fixed point of EM


CHUNK_ELEMENTS = 2 ** 23  # episodes go in chunks whose largest tensor has at most this many entries


# ... but the one-reset route takes at least this many episodes per chunk: its 2 H - 1 Sinkhorn
# solves per chunk are small batched ops whose fixed cost dominates small chunks.
MIN_ONE_RESET_EPISODES = 32


# Past the enumeration limit, the segment route while an episode's H (H + 1) / 2 segment problems
# of K x K hold at most this many entries (N = K = 8 at H = 25 or 41: 21 k, 55 k), else the
# one-reset route, whose cost grows as H instead of H^2 (benchmarks/estep_chain.py).
MAX_SEGMENT_ENTRIES = 2 ** 16


class ChainPosterior(NamedTuple):
    """The chain E-step's result."""

    lam: torch.Tensor  # [M, H, N, K] marginals p(sigma_t(i) = k | a, o, G)
    log_evidence: float  # sum over episodes of log p(a | o, G)
    expected_switches: float  # sum over episodes and t >= 2 of p(sigma_t != sigma_{t-1} | data)
    episode_evidence: torch.Tensor  # [M] each episode's log p(a | o, G)
    episode_switches: torch.Tensor  # [M] each episode's expected switches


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
    log_stay, log_move = log_transition(eps, p)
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
    log_stay, log_move = log_transition(eps, p)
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
    log_stay, log_move = log_transition(eps, p)
    emission = log_lik.gather(3, paths[..., None])[..., 0].sum((1, 2))  # [M]
    stays = (paths[:, 1:] == paths[:, :-1]).all(-1)  # [M, H - 1]
    transition = torch.where(stays, log_stay, log_move).sum(1) if h > 1 else 0.0
    return emission + transition - math.log(p)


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
    # min and max are finite exactly when every entry is (NaN propagates into both): two
    # reductions instead of a boolean tensor as large as the many-agent E-step's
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
