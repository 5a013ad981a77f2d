"""The scripted expert: a PD controller toward the assigned landmark with short-range repulsion.

It sees what a learned policy sees, (o_i, g_i), so it is itself a goal-conditioned policy
pi(a | o, g) and shares every code path (generation, evaluation) with the learners. One
exception: agents whose goals are equal (they share a landmark) aim at a ring around it instead
of its centre, which the expert reads off the team's goals; with one agent per landmark that
never happens and the controller is the per-agent one.
"""

from __future__ import annotations

import math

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
        to_goal = self._ring_point(goal, pos) - pos  # [B, N, 2]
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

    def _ring_point(self, goal: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """Where each agent heads [B, N, 2]: its goal, or, where n > 1 agents share that goal
        and the agent is within twice the ring's radius R = share_spacing / (2 sin(pi / n)), a
        point moving out to the nearest point of the ring (reached at distance R): n agents fit
        on it share_spacing apart and repulsion spreads them along it. Farther out it heads for
        the goal itself, as an agent alone would. Without shared goals this is `goal` itself, to
        the bit.
        """
        same = (goal[..., :, None, :] == goal[..., None, :, :]).all(-1)  # [B, N, N]
        sharing = same.sum(-1, keepdim=True)  # [B, N, 1] agents on my goal, me included
        if not bool((sharing > 1).any()):
            return goal
        n = sharing.to(goal.dtype)
        radius = torch.where(sharing > 1, self.config.share_spacing / (2 * torch.sin(math.pi / n)), 0.0)
        offset = pos - goal
        dist = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
        # an agent exactly on the goal leaves along an angle of its own index (no 0 / 0)
        index = torch.arange(goal.shape[-2], device=goal.device, dtype=goal.dtype)[:, None]
        angle = 2 * math.pi * index / goal.shape[-2]
        fallback = torch.cat([torch.cos(angle), torch.sin(angle)], -1).expand_as(offset)
        unit = torch.where(dist > 1e-6, offset / dist.clamp_min(1e-6), fallback)
        near = ((2 * radius - dist) / radius.clamp_min(1e-6)).clamp(0.0, 1.0)  # 1 within R, 0 beyond 2 R
        return goal + near * radius * unit
