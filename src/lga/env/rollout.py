"""Roll a goal-conditioned policy out in the batched environment and record everything."""

from __future__ import annotations

from typing import Any

import torch

from lga.env.navenv import NavEnv, Policy, Trajectories
from lga.env.physics import assigned_goal

__all__ = ["Policy", "Trajectories", "rollout", "rollout_stepwise"]


def rollout(env: NavEnv, policy: Policy, seed: int | None = None,
            options: dict[str, Any] | None = None, noise: float = 0.0,
            noise_generator: torch.Generator | None = None) -> Trajectories:
    """Run one episode in each of the env's B slots with the policy following z^t.

    Through `NavEnv.rollout_episode`: with the numba backend a whole episode costs one kernel
    call per step; the result is `rollout_stepwise`'s, bit for bit.

    Args:
        env: the environment; its batch size B is the number of episodes.
        policy: (obs [B, N, D], assigned goal [B, N, 2] absolute) -> action [B, N, 2].
        seed: reset seed; None goes on with the env's generator.
        options: reset options (scripted scene, assignment, schedule; NavEnv.reset).
        noise: standard deviation of the Gaussian noise added to each action before clipping.
        noise_generator: where the noise is drawn from; None: the env's generator.

    Returns:
        The B episodes, batch first: o^t, the executed (noisy, clipped) actions, G^t, rewards,
        contacts, the hidden z^t, positions including the start, and the final distance.
    """
    return env.rollout_episode(policy, seed=seed, options=options, noise=noise,
                               noise_generator=noise_generator)


@torch.no_grad()
def rollout_stepwise(env: NavEnv, policy: Policy, seed: int | None = None,
                     options: dict[str, Any] | None = None, noise: float = 0.0,
                     noise_generator: torch.Generator | None = None) -> Trajectories:
    """`rollout` through the public `reset` / `step` API, one step at a time (the reference):
    the same arguments and the same result.
    """
    obs, goals = env.reset(seed=seed, options=options)
    h = env.config.horizon
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in
                                          ("obs", "act", "goals", "rew", "col", "z", "pos")}
    rec["pos"].append(env.state.pos.clone())
    for _ in range(h):
        z = env.state.assignment
        action = policy(obs, env.dynamics.acting_goal(env.state, assigned_goal(goals, z)))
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
