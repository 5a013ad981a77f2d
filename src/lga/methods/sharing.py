"""lga's default E-step: the chain over joint maps with the exclusivity prior, routed by size.

- `joint`: exact forward-backward over all S = K^N joint maps (lga.methods.joint_chain) while
  S <= MAX_JOINT_MAPS (N = K = 3: 27 maps; N = 6, K = 3: 729; N = 3, K = 6: 216).
- `one-goal`: beyond, where K >= N and beta sits at its cap, the one-goal-per-agent chain
  (lga.methods.chain: exact up to 5 040 maps, segments, one reset), which the joint chain at
  the cap is up to exp(-cap) of prior mass. Its posterior never shares a goal, so beta stays
  at the cap there: sharing is learned only where the joint maps can be enumerated, or by
  the per-agent route.
- `agents`: otherwise (K < N, or a lowered beta, past the limit) one chain per agent coupled by
  the prior's mean field (lga.methods.agent_chains), an approximation whose eps is a
  per-agent switch rate.

Every route returns what the M-steps of eps (expected switches) and beta (expected shared pairs
per draw from the prior) need.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from lga.methods.agent_chains import agent_chains_posterior
from lga.methods.chain import CHUNK_ELEMENTS, chain_posterior
from lga.methods.exclusivity import EXCLUSIVITY_CAP, joint_maps, log_prior, shared_pairs
from lga.methods.joint_chain import joint_chain_posterior

MAX_JOINT_MAPS = 2 ** 16  # joint maps enumerated exactly up to this many (N = 16 on K = 2)


class SharingPosterior(NamedTuple):
    """The E-step's result and the statistics of its prior."""

    lam: torch.Tensor  # [M, H, N, K] marginals p(z_t(i) = k | a)
    log_evidence: float  # sum over episodes of log p(a | o, G) (the per-agent route: approximate)
    switches: float  # expected switches (of the joint map; per agent, summed, on the agents route)
    draws: float  # draws from the prior: M first maps + the expected jumps (agents route: M)
    pairs: float  # expected shared pairs C summed over those draws
    route: str  # "joint", "one-goal" or "agents"
    n_states: int  # states one chain ranges over: K^N, the injective maps' P, or K


def sharing_route(n: int, k: int, beta: float, max_joint_maps: int = MAX_JOINT_MAPS,
                  cap: float = EXCLUSIVITY_CAP) -> str:
    """The route `sharing_posterior` takes for N agents, K goals and exclusivity beta.

    Args:
        n: N agents.
        k: K goals.
        beta: the exclusivity prior's strength.
        max_joint_maps: the most joint maps enumerated.
        cap: beta's cap (at it, K >= N goes the one-goal-per-agent way past the limit).

    Returns:
        "joint", "one-goal" or "agents".
    """
    if k ** n <= max_joint_maps:
        return "joint"
    return "one-goal" if k >= n and beta >= cap else "agents"


def _checked(log_lik: torch.Tensor) -> torch.Tensor:
    """log_lik on the CPU after checking that it is [M, H, N, K] and finite."""
    if log_lik.dim() != 4:
        raise ValueError(f"log_lik must be [M, H, N, K], got shape {tuple(log_lik.shape)}")
    log_lik = log_lik.cpu()
    if log_lik.numel() and not all(math.isfinite(float(v)) for v in (log_lik.amax(), log_lik.amin())):
        raise ValueError("log_lik must be finite")
    return log_lik


def sharing_posterior(log_lik: torch.Tensor, eps: float, beta: float,
                      max_joint_maps: int = MAX_JOINT_MAPS, dtype: torch.dtype = torch.float64
                      ) -> SharingPosterior:
    """The chain with the exclusivity prior pi_beta for log_lik [M, H, N, K] (module docstring).

    Args:
        log_lik: [M, H, N, K] emission log-likelihoods (any dtype or device; computed in float64
            on the CPU chunk by chunk), finite.
        eps: the switch rate per step, in [0, 1).
        beta: the exclusivity prior's strength, in [0, EXCLUSIVITY_CAP].
        max_joint_maps: the most joint maps enumerated (tests lower it).
        dtype: lambda's dtype.

    Returns:
        SharingPosterior, lambda on the CPU.

    Raises:
        ValueError: log_lik not 4-D or not finite, or eps outside [0, 1).
    """
    if not 0.0 <= eps < 1.0:
        raise ValueError(f"eps={eps} outside [0, 1)")
    log_lik = _checked(log_lik)
    m, h, n, k = log_lik.shape
    route = sharing_route(n, k, beta, max_joint_maps)
    if route == "one-goal":
        one_goal = chain_posterior(log_lik, eps, dtype=dtype)
        return SharingPosterior(one_goal.lam, one_goal.log_evidence, one_goal.expected_switches,
                                m + one_goal.expected_switches, 0.0, route, math.perm(k, n))
    lam = torch.empty(log_lik.shape, dtype=dtype)
    evidence = switches = draws = pairs = 0.0
    if route == "joint":
        maps = joint_maps(n, k)  # [S, N]
        prior, cost = log_prior(beta, maps, k), shared_pairs(maps, k)  # [S], [S]
        per_episode, states = h * len(maps) * 3, len(maps)
    else:
        per_episode, states = h * n * k * 8, k
    size = max(1, CHUNK_ELEMENTS // per_episode)
    for a in range(0, m, size):
        c = slice(a, min(a + size, m))
        chunk = log_lik[c].double()
        if route == "joint":
            post = joint_chain_posterior(chunk, eps, prior, maps, cost)
        else:
            post = agent_chains_posterior(chunk, eps, beta)
        lam[c] = post.lam
        evidence += float(post.log_evidence.sum())
        switches += float(post.switches.sum())
        pairs += float(post.start_pairs.sum() + post.jump_pairs.sum())
        draws += (c.stop - c.start) + (float(post.switches.sum()) if route == "joint" else 0.0)
    return SharingPosterior(lam, evidence, switches, draws, pairs, route, states)
