"""Roll a goal-conditioned policy out in the batched environment and record everything."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from lga.env import NavEnv, assigned_goal

# pi(a | o, g): obs [B, N, D], assigned goal [B, N, 2] (absolute) -> action [B, N, 2]
Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Trajectories:
    """B recorded episodes of horizon H. `assignments` is the hidden label: evaluation only."""

    observations: torch.Tensor  # [B, H, N, D]
    actions: torch.Tensor  # [B, H, N, 2] executed (noisy, clipped) actions
    goals: torch.Tensor  # [B, H, K, 2] G^t seen at step t
    rewards: torch.Tensor  # [B, H, N]
    collisions: torch.Tensor  # [B, H, N]
    assignments: torch.Tensor  # [B, H, N] z^t
    positions: torch.Tensor  # [B, H + 1, N, 2] including the start
    final_distance: torch.Tensor  # [B, N] to the assigned landmark after the last step


@torch.no_grad()
def rollout(env: NavEnv, policy: Policy, seed: int | None = None,
            options: dict[str, Any] | None = None, noise: float = 0.0,
            noise_generator: torch.Generator | None = None) -> Trajectories:
    """Run one episode in each of the env's B slots with the policy following z^t."""
    obs, goals = env.reset(seed=seed, options=options)
    h = env.config.horizon
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in
                                          ("obs", "act", "goals", "rew", "col", "z", "pos")}
    rec["pos"].append(env.state.pos.clone())
    for _ in range(h):
        z = env.state.assignment
        action = policy(obs, assigned_goal(goals, z))
        if noise > 0:
            gen = noise_generator if noise_generator is not None else env.generator
            eps = torch.randn(action.shape, generator=gen, dtype=torch.float64)
            action = action + noise * eps.to(device=action.device, dtype=action.dtype)
        action = torch.clamp(action, -1.0, 1.0)
        rec["obs"].append(obs)
        rec["act"].append(action)
        rec["goals"].append(goals)
        rec["z"].append(z.clone())
        out = env.step(action)
        rec["rew"].append(out.reward)
        rec["col"].append(out.collisions)
        rec["pos"].append(env.state.pos.clone())
        obs, goals = out.obs, out.goals
    return Trajectories(
        observations=torch.stack(rec["obs"], 1), actions=torch.stack(rec["act"], 1),
        goals=torch.stack(rec["goals"], 1), rewards=torch.stack(rec["rew"], 1),
        collisions=torch.stack(rec["col"], 1), assignments=torch.stack(rec["z"], 1),
        positions=torch.stack(rec["pos"], 1), final_distance=env.goal_distance(),
    )
