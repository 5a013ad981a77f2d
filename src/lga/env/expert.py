"""The scripted expert: a PD controller toward the assigned landmark with short-range repulsion.

It sees exactly what a learned policy sees, (o_i, g_i), so it is itself a goal-conditioned
policy pi(a | o, g) and shares every code path (generation, evaluation) with the learners.
"""

from __future__ import annotations

import torch

from lga.config import ExpertConfig
from lga.env.policy_inputs import obs_position


class PDExpert:
    """u_i = clip(kp (g_i - p_i) - kd v_i + avoidance of agents closer than repulse_radius).

    The avoidance pushes away from near agents and fades out within `settle_radius` of the
    agent's own landmark, where holding position matters more.
    """

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()

    def __call__(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """obs [B, N, D], goal [B, N, 2] absolute -> force command [B, N, 2] in [-1, 1]."""
        c = self.config
        vel = obs[..., 0:2]
        pos = obs_position(obs)
        to_goal = goal - pos  # [B, N, 2]
        rel = obs[..., 4:].unflatten(-1, (-1, 2))  # [B, N, N-1, 2] others minus self
        dist = torch.linalg.vector_norm(rel, dim=-1, keepdim=True).clamp_min(1e-6)
        push = torch.clamp(c.repulse_radius - dist, min=0.0) / c.repulse_radius  # [B, N, N-1, 1]
        away = -rel / dist
        fade = torch.clamp(torch.linalg.vector_norm(to_goal, dim=-1, keepdim=True)
                           / c.settle_radius, max=1.0)  # [B, N, 1]
        avoidance = c.repulse_gain * fade * (push * away).sum(dim=-2)
        # Near its landmark an agent in contact aims up to settle_shift off-centre, away from
        # its neighbours, so two landmarks closer than two radii can both be reached.
        crowd = (torch.clamp(c.contact_range - dist, min=0.0) / c.contact_range * away).sum(dim=-2)
        crowd_norm = torch.linalg.vector_norm(crowd, dim=-1, keepdim=True).clamp_min(1.0)
        shift = c.settle_shift * crowd / crowd_norm
        u = c.kp * (to_goal + shift) - c.kd * vel + avoidance
        return torch.clamp(u, -1.0, 1.0)
