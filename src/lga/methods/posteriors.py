"""Posteriors over goal indices at one step, or summed over steps: per agent (eq. 7's mean
field) or over one-goal-per-agent maps (exact by enumeration for small N, Sinkhorn beyond).

Shared by lga's E-step (lga.methods.lga) and the temporal chain (lga.methods.chain).
"""

from __future__ import annotations

import itertools
import math

import torch

MAX_EXACT_MAPS = 5040  # injective maps enumerated exactly up to this many (N = K = 7)
SINKHORN_ITERS = 100


def injective_maps(n: int, k: int) -> torch.Tensor:
    """Every injective map from N agents to K goals  [P, N] with P = K! / (K - N)!.

    Args:
        n: N agents.
        k: K goals.

    Returns:
        [P, N] long, row p the goals of agents 0..N-1, in itertools.permutations order.
    """
    return torch.tensor(list(itertools.permutations(range(k), n)), dtype=torch.long)


def independent_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent softmax over goals: log_joint [..., N, K] -> (lambda, log normaliser [...]).

    Args:
        log_joint: [..., N, K] log prior + log-likelihood of each agent's goal.

    Returns:
        (lambda [..., N, K], each agent's row summing to one; log normaliser [...], summed
        over the N agents).
    """
    log_z = torch.logsumexp(log_joint, dim=-1)  # [..., N]
    return torch.exp(log_joint - log_z.unsqueeze(-1)), log_z.sum(-1)


def assignment_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Marginals of p(sigma) ∝ exp(sum_i log_joint[i, sigma(i)]) over injective maps sigma.

    log_joint [B, N, K] -> (lambda [B, N, K], log normaliser [B]). Exact by enumeration when
    there are at most MAX_EXACT_MAPS maps; otherwise Sinkhorn's marginals (row sums one, column
    sums at most one) with the mean-field bound as the normaliser.

    Args:
        log_joint: [B, N, K] log score of agent i taking goal k, K >= N.

    Returns:
        (lambda [B, N, K] marginals p(sigma(i) = k); log normaliser [B], exact log sum over maps
        or Sinkhorn's approximation).
    """
    b, n, k = log_joint.shape
    if math.perm(k, n) <= MAX_EXACT_MAPS:
        maps = injective_maps(n, k).to(log_joint.device)  # [P, N]
        score = log_joint[:, torch.arange(n, device=log_joint.device), maps].sum(-1)  # [B, P]
        log_z = torch.logsumexp(score, dim=1)  # [B]
        p = torch.exp(score - log_z.unsqueeze(1))  # [B, P]
        onehot = torch.nn.functional.one_hot(maps, k).to(log_joint.dtype)  # [P, N, K]
        return torch.einsum("bp,pnk->bnk", p, onehot), log_z
    return sinkhorn_posterior(log_joint)


def sinkhorn_posterior(log_joint: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Approximate marginals for large N: Sinkhorn on a K x K matrix padded with dummy agents.

    Rows sum to one exactly; after SINKHORN_ITERS iterations columns sum to one within ~1e-2.

    Args:
        log_joint: [B, N, K] log score of agent i taking goal k, K >= N.

    Returns:
        (lambda [B, N, K]; sum lambda log_joint + the entropy of lambda [B], a mean-field
        stand-in for the log normaliser).
    """
    b, n, k = log_joint.shape
    pad = torch.zeros(b, k - n, k, dtype=log_joint.dtype, device=log_joint.device)
    log_p = torch.cat([log_joint, pad], dim=1)  # [B, K, K]
    for _ in range(SINKHORN_ITERS):
        log_p = log_p - torch.logsumexp(log_p, dim=2, keepdim=True)
        log_p = log_p - torch.logsumexp(log_p, dim=1, keepdim=True)
    lam = torch.exp(log_p[:, :n])
    lam = lam / lam.sum(-1, keepdim=True)
    entropy = -(lam * torch.log(lam.clamp_min(1e-30))).sum((1, 2))
    return lam, (lam * log_joint).sum((1, 2)) + entropy
