"""The physics of `NavEnv` in torch: the reference, Farama mpe2 1.1.1 `simple_spread_v3`, batched.

Read it against mpe2's `_mpe_utils/core.py` (`World.step`): one step of B episodes is

    action force   u_i = sensitivity * clip(a_i, -1, 1)                (apply_action_force)
    contact force  f_ij = c (p_i - p_j) / d_ij * k softplus((2 r - d_ij) / k), f_ji = -f_ij
                   for every pair of agents                            (apply_environment_force)
    integration    p_i += v_i dt;  v_i = v_i (1 - damping) + (F_i / m) dt   (integrate_state)

with d_ij = |p_i - p_j|, softplus(x) = log(1 + e^x) (mpe2's `np.logaddexp(0, x)`), c the
contact force, k the contact margin, r the agent radius; landmarks do not collide. Then what the
new state shows: the contacts (d_ij < 2 r), lga's goal-conditioned reward
r_i = -|p_i - G_{z_i}| - penalty * contacts_i (mpe2's simple_spread rewards covering landmarks
instead) and the observation o_i = (v_i, p_i, p_j - p_i for j != i in increasing j) (mpe2's
without the landmarks, which lga passes as goals). Everything is [B, N, ...] tensors, on any
device and under autograd; tests/test_env_mpe2.py checks this file against mpe2 to 1e-9.

Native action: u in [-1, 1]^2. mpe2's continuous action a = [no_op, left, right, down, up] in
[0, 1]^5 gives the force (a[2] - a[1], a[4] - a[3]) * 5, so u is exactly
a = [0, max(-u_x, 0), max(u_x, 0), max(-u_y, 0), max(u_y, 0)] (`to_mpe2_action`). Actions
outside [-1, 1] are clipped, as mpe2's ClipOutOfBoundsWrapper does.

`lga.env.backend.TorchPhysics` runs this file as a backend of `NavEnv`;
`lga.env.fast.NumbaPhysics` is the compiled one for the CPU (within float rounding of this one).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import torch

from lga.config import EnvConfig


def other_agent_index(n_agents: int) -> torch.Tensor:
    """[N, N-1] long: row i is 0 .. N-1 without i (the observation's order of the others)."""
    idx = torch.arange(n_agents)
    return torch.stack([idx[idx != i] for i in range(n_agents)])


@functools.lru_cache(maxsize=32)
def _cached_other_agent_index(n_agents: int, device: torch.device) -> torch.Tensor:
    """`other_agent_index(n_agents)` on `device`, built once (private and read only)."""
    return other_agent_index(n_agents).to(device)


def offsets_to_others(pos: torch.Tensor) -> torch.Tensor:
    """p_j - p_i for each agent i and its others j in increasing order  [B, N, N-1, 2]; pos [B, N, 2]."""
    others = _cached_other_agent_index(pos.shape[1], pos.device)  # [N, N-1]
    return pos[:, others, :] - pos[:, :, None, :]


def observe(pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
    """o_i = (v_i, p_i, p_j - p_i for j != i in increasing j)  [B, N, 4 + 2 (N-1)]."""
    return torch.cat([vel, pos, offsets_to_others(pos).flatten(2)], dim=-1)


def assigned_goal(goals: torch.Tensor, assignment: torch.Tensor) -> torch.Tensor:
    """G_{z_i}: goals [..., K, 2], assignment [..., N] long in [0, K) -> [..., N, 2]."""
    idx = assignment.unsqueeze(-1).expand(*assignment.shape, 2)
    return torch.gather(goals, -2, idx)


def goal_distance(pos: torch.Tensor, goals: torch.Tensor, assignment: torch.Tensor) -> torch.Tensor:
    """|p_i - G_{z_i}|  [B, N]."""
    return torch.linalg.vector_norm(pos - assigned_goal(goals, assignment), dim=-1)


def distances(rel: torch.Tensor) -> torch.Tensor:
    """|d| of offsets [..., 2] as mpe2 takes it, sqrt(dx^2 + dy^2)  [...]."""
    return torch.sqrt((rel * rel).sum(-1))


def contacts(pos: torch.Tensor, cfg: EnvConfig) -> torch.Tensor:
    """Other agents within 2 r of each agent (mpe2's `is_collision`)  [B, N] long."""
    return (distances(offsets_to_others(pos)) < 2 * cfg.agent_radius).sum(-1)


def action_force(action: torch.Tensor, cfg: EnvConfig) -> torch.Tensor:
    """The force of the actions  [B, N, 2]: mpe2's ClipOutOfBoundsWrapper, then
    `agent.action.u *= sensitivity`.
    """
    return torch.clamp(action, -1.0, 1.0) * cfg.sensitivity


def environment_force(pos: torch.Tensor, cfg: EnvConfig) -> torch.Tensor:
    """The contact force on each agent, summed over the others (mpe2 `get_collision_force`)  [B, N, 2]."""
    away = -offsets_to_others(pos)  # [B, N, N-1, 2] p_i - p_j: mpe2's delta_pos, from j to i
    dist = distances(away)  # [B, N, N-1]
    k = cfg.contact_margin
    penetration = torch.logaddexp(torch.zeros_like(dist), -(dist - 2 * cfg.agent_radius) / k) * k
    force = cfg.contact_force * away / dist[..., None] * penetration[..., None]
    return force.sum(2)


def integrate_state(pos: torch.Tensor, vel: torch.Tensor, force: torch.Tensor,
                    cfg: EnvConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(p^{t+1}, v^{t+1}): the position moves with the previous velocity (mpe2's order)."""
    return pos + vel * cfg.dt, vel * (1 - cfg.damping) + (force / cfg.mass) * cfg.dt


class Step(NamedTuple):
    """What one step of B episodes produces."""

    pos: torch.Tensor  # [B, N, 2] p^{t+1}
    vel: torch.Tensor  # [B, N, 2] v^{t+1}
    obs: torch.Tensor  # [B, N, D] o^{t+1}
    reward: torch.Tensor  # [B, N] -|p_i^{t+1} - G_{z_i}| - penalty * contacts
    contacts: torch.Tensor  # [B, N] long: other agents within 2 r of agent i


def step(pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor, goals: torch.Tensor,
         assignment: torch.Tensor, cfg: EnvConfig) -> Step:
    """One mpe2 step of B episodes, then what the new state shows (see the module docstring)."""
    force = action_force(action, cfg) + environment_force(pos, cfg)
    pos, vel = integrate_state(pos, vel, force, cfg)
    hits = contacts(pos, cfg)
    reward = -goal_distance(pos, goals, assignment) - cfg.collision_penalty * hits.to(pos.dtype)
    return Step(pos, vel, observe(pos, vel), reward, hits)


def to_mpe2_action(u: np.ndarray) -> np.ndarray:
    """Our force command [..., 2] (clipped to [-1, 1]) as mpe2's continuous action [..., 5]."""
    u = np.clip(u, -1.0, 1.0)
    zero = np.zeros_like(u[..., 0])
    return np.stack(
        [zero, np.maximum(-u[..., 0], 0), np.maximum(u[..., 0], 0),
         np.maximum(-u[..., 1], 0), np.maximum(u[..., 1], 0)],
        axis=-1,
    )
