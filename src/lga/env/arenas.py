"""Arena factories: the paper's task with an arena and a horizon that grow with N."""

from __future__ import annotations

import math
from typing import Any

from lga.config import EnvConfig

PAPER_AGENTS = 3  # the paper's arena [-1, 1]^2 and horizon 25 are for N = 3 agents


def scaled_env_config(n_agents: int, n_goals: int | None = None, **overrides: Any) -> EnvConfig:
    """The many-agent setting: the paper's task with an arena and a horizon that grow with N.

    The half-side grows as sqrt(N / 3), so agents (and, for K = N, landmarks) are as dense as in
    the paper's N = 3 arena [-1, 1]^2; the horizon grows with the side, 25 sqrt(N / 3) steps
    rounded up, so an agent at full speed (about 0.2 units per step) can cross the same share of
    the arena as in the paper. N <= 3 gives the paper's arena and horizon exactly. Both grow
    because the scripted expert fails without either, by crowding in the fixed arena and by
    distance in a larger one with 25 steps (benchmarks/README.md, `expert_quality.py
    --vs-agents`).

    Args:
        n_agents: N.
        n_goals: K; None: K = N.
        **overrides: other EnvConfig fields; "arena" or "horizon" here replace the scaled values.

    Returns:
        The EnvConfig (its own checks apply: an invalid field is a ValueError).
    """
    fields = {**scaled_arena(n_agents), **overrides}
    return EnvConfig(n_agents=n_agents, n_goals=n_agents if n_goals is None else n_goals, **fields)


def scaled_arena(n_agents: int) -> dict[str, Any]:
    """The arena half-side and horizon of `scaled_env_config` for N agents, as explicit
    EnvConfig values (what `lga generate --scaled-arena` stores, so a stored config never
    scales twice).

    Args:
        n_agents: N; N <= 3 gives the paper's arena and horizon.

    Returns:
        {"arena": half-side in world units, paper's x max(1, sqrt(N / 3)); "horizon": steps,
        25 x the same factor rounded up}.
    """
    scale = max(1.0, math.sqrt(n_agents / PAPER_AGENTS))
    paper = EnvConfig()
    return {"arena": paper.arena * scale, "horizon": math.ceil(paper.horizon * scale - 1e-9)}
