"""What a goal-conditioned policy pi(a | o, g) reads: lga's observation and a goal relative to the agent."""

from __future__ import annotations

import torch


def obs_position(obs: torch.Tensor) -> torch.Tensor:
    """The agent's own absolute position inside an observation [..., D] -> view [..., 2]
    (lga's layout: velocity, then position; `lga.env.physics.observe`).
    """
    return obs[..., 2:4]


def policy_input(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Input of pi(a | o, g): obs [..., D], absolute goal [..., 2] -> [..., D + 2] = (o, g - p_i).

    A relative goal makes "go to g" translation invariant, which a small MLP learns far more
    easily than absolute coordinates.
    """
    return torch.cat([obs, goal - obs_position(obs)], dim=-1)


def all_goal_inputs(obs: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Policy inputs for every (agent, candidate goal) pair: obs [..., N, D], goals [..., K, 2]
    -> [..., N, K, D + 2], row (i, k) = policy_input(o_i, G_k).
    """
    n, k = obs.shape[-2], goals.shape[-2]
    obs_nk = obs.unsqueeze(-2).expand(*obs.shape[:-1], k, obs.shape[-1])
    goals_nk = goals.unsqueeze(-3).expand(*goals.shape[:-2], n, k, 2)
    return policy_input(obs_nk, goals_nk)
