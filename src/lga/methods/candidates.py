"""Candidate pruning for many agents: which goals the E-step scores for each (episode, agent).

With N agents and K goals, scoring every pair costs T N K decoder rows per E-step (at N = K = 50
and 500 demonstrations of 103 steps, 129 M rows). A demonstrator heads for its goal,
so its own goal is almost always among the few landmarks it comes nearest to during the
episode, and that is read off positions and G alone (the dataset's positions, or lga's
observation layout; data without positions scores every goal). So, per (episode, agent),
only the C goals with the smallest distance to the agent over
the episode are scored (`nearest_goals`); C >= K scores all, exactly as without pruning.
How often the hidden goal is a candidate is measured by `benchmarks/train_speed.py --coverage`
(docs/decisions/many-agents.md).

A pruned goal of an agent-step gets the value of its lowest-scoring candidate there
(lga.methods.base.log_likelihood): every one-goal-per-agent map stays possible (a pruned
-inf could leave no injective map at all), and the posterior treats the pruned goals as no
likelier than the least likely candidate. This is the approximation: the posterior is exact
wherever the pruned goals are in truth at most that likely, and exact everywhere with C >= K.
Nothing here reads the hidden assignment; `TrainingData` holds only the unlabelled arrays.
"""

from __future__ import annotations

import math

import torch

EPISODES_PER_CHUNK = 256


def nearest_goals(positions: torch.Tensor, goals: torch.Tensor, horizon: int, count: int,
                  observed: torch.Tensor | None = None) -> torch.Tensor:
    """Per episode and agent, the `count` goals the agent comes nearest to  [M, N, C].

    min over the observed t of |p_i^t - G_k^t|, with positions p [T, N, G] and goals [T, K, G],
    T = M H steps; ordered nearest first (ties by goal index). An agent-step nobody observed holds
    a placeholder position and does not count.

    Args:
        positions: [T, N, G] agent positions, T = M H.
        goals: [T, K, G] goals per step.
        horizon: H, the steps of each episode in the flat layout.
        count: C, how many goals to keep (min(C, K) are returned).
        observed: [T, N] bool, the real, observed agent-steps (None: all).

    Returns:
        [M, N, min(C, K)] long goal indices.
    """
    t, n, _ = positions.shape
    k = goals.shape[1]
    m = t // horizon
    parts = []
    for e in range(0, m, EPISODES_PER_CHUNK):
        steps = slice(e * horizon, min(e + EPISODES_PER_CHUNK, m) * horizon)
        dist = torch.cdist(positions[steps].double(), goals[steps].double())  # [c H, N, K]
        if observed is not None:
            dist = dist.masked_fill(~observed[steps, :, None], math.inf)
        closest = dist.view(-1, horizon, n, k).amin(1)  # [c, N, K]
        parts.append(torch.sort(closest, dim=-1, stable=True).indices[..., :min(count, k)])
    return torch.cat(parts)


def coverage(candidates: torch.Tensor, assignments: torch.Tensor) -> float:
    """Share of (episode, step, agent) whose hidden goal is among its candidates (measurement
    only: for benchmarks and tests, never for a learner). candidates [M, N, C], assignments
    [M, H, N].

    Args:
        candidates: [M, N, C] goal indices per (episode, agent).
        assignments: [M, H, N] the hidden goals z^t.

    Returns:
        The share in [0, 1].
    """
    hit = (candidates[:, None] == assignments[..., None]).any(-1)  # [M, H, N]
    return float(hit.double().mean())
