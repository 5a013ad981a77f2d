"""Batched multi-agent goal-conditioned navigation with mpe2 simple_spread physics.

One `NavEnv` steps B episodes at once as tensors `[B, N, 2]`, on any torch device. The
physics reproduces Farama mpe2 1.1.1 `simple_spread_v3` step for step (see tests/test_env_mpe2.py).

Native action: a 2-D force command u in [-1, 1]^2. mpe2's continuous action is
a = [no_op, left, right, down, up] in [0, 1]^5 with force (a[2] - a[1], a[4] - a[3]) * 5, so
u corresponds exactly to a = [0, max(-u_x, 0), max(u_x, 0), max(-u_y, 0), max(u_y, 0)]
(`to_mpe2_action`). Actions outside [-1, 1] are clipped, as mpe2's ClipOutOfBoundsWrapper does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig


@dataclass
class NavState:
    """Full simulator state of B episodes. `assignment` is hidden from every learner."""

    pos: torch.Tensor  # [B, N, 2]
    vel: torch.Tensor  # [B, N, 2]
    goals: torch.Tensor  # [B, K, 2] landmark positions G^t
    assignment: torch.Tensor  # [B, N] long, z^t: index of agent i's landmark
    t: int = 0


@dataclass
class StepResult:
    obs: torch.Tensor  # [B, N, obs_dim]
    goals: torch.Tensor  # [B, K, 2]
    reward: torch.Tensor  # [B, N]
    collisions: torch.Tensor  # [B, N] number of other agents in contact with agent i
    done: bool


def to_mpe2_action(u: np.ndarray) -> np.ndarray:
    """Map our native force command [..., 2] in [-1, 1] to mpe2's continuous action [..., 5]."""
    u = np.clip(u, -1.0, 1.0)
    zero = np.zeros_like(u[..., 0])
    return np.stack(
        [zero, np.maximum(-u[..., 0], 0), np.maximum(u[..., 0], 0),
         np.maximum(-u[..., 1], 0), np.maximum(u[..., 1], 0)],
        axis=-1,
    )


def other_agent_index(n_agents: int) -> torch.Tensor:
    """[N, N-1] indices of the other agents of each agent, in increasing order."""
    idx = torch.arange(n_agents)
    return torch.stack([idx[idx != i] for i in range(n_agents)])


def observe(pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
    """o_i = (own velocity, own position, other agents' positions relative to i)  [B, N, obs_dim]."""
    n = pos.shape[1]
    others = other_agent_index(n).to(pos.device)  # [N, N-1]
    rel = pos[:, others, :] - pos[:, :, None, :]  # [B, N, N-1, 2]
    return torch.cat([vel, pos, rel.flatten(2)], dim=-1)


def obs_position(obs: torch.Tensor) -> torch.Tensor:
    """The agent's own absolute position inside an observation [..., obs_dim] -> [..., 2]."""
    return obs[..., 2:4]


def policy_input(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Input of pi(a | o, g): the observation and the goal relative to the agent.

    A relative goal makes "go to g" translation invariant, which a small MLP learns far more
    easily than absolute coordinates. obs [..., D], goal [..., 2] absolute -> [..., D + 2].
    """
    return torch.cat([obs, goal - obs_position(obs)], dim=-1)


def all_goal_inputs(obs: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Policy inputs for every (agent, candidate goal) pair.

    obs [..., N, D], goals [..., K, 2] -> [..., N, K, D + 2].
    """
    n, k = obs.shape[-2], goals.shape[-2]
    obs_nk = obs.unsqueeze(-2).expand(*obs.shape[:-1], k, obs.shape[-1])
    goals_nk = goals.unsqueeze(-3).expand(*goals.shape[:-2], n, k, 2)
    return policy_input(obs_nk, goals_nk)


def assigned_goal(goals: torch.Tensor, assignment: torch.Tensor) -> torch.Tensor:
    """G_{z_i}: goals [..., K, 2], assignment [..., N] -> [..., N, 2]."""
    idx = assignment.unsqueeze(-1).expand(*assignment.shape, 2)
    return torch.gather(goals, -2, idx)


def random_assignment(batch: int, n_agents: int, n_goals: int,
                      generator: torch.Generator) -> torch.Tensor:
    """A uniformly random injective map agents -> goals for each episode  [B, N] long."""
    keys = torch.rand(batch, n_goals, generator=generator, dtype=torch.float64)
    return torch.argsort(keys, dim=1)[:, :n_agents]


class NavEnv:
    """B parallel episodes of N agents navigating to K landmarks, one landmark per agent."""

    def __init__(self, config: EnvConfig | None = None, batch_size: int = 1,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> None:
        self.config = config or EnvConfig()
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: must be at least 1")
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.dtype = dtype
        self.generator = torch.Generator()  # on CPU: the same seed gives the same scenes on any device
        self._state: NavState | None = None
        n = self.config.n_agents
        self._eye = torch.eye(n, dtype=torch.bool, device=self.device)

    @property
    def state(self) -> NavState:
        if self._state is None:
            raise RuntimeError("NavEnv.reset() must be called before stepping or reading the state")
        return self._state

    def _batched(self, value: Any, shape: tuple[int, ...], name: str,
                 dtype: torch.dtype) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(value), dtype=dtype)
        if t.shape == shape[1:]:
            t = t.expand(shape)
        if tuple(t.shape) != shape:
            raise ValueError(f"options[{name!r}] has shape {tuple(t.shape)}; expected {shape[1:]} or {shape}")
        return t.to(self.device).clone()

    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Start B episodes; returns (obs [B, N, D], goals [B, K, 2]).

        options may fix "agent_pos" [N, 2] or [B, N, 2], "landmark_pos" [K, 2] or [B, K, 2],
        and "assignment" [N] or [B, N]; anything not given is drawn from the seeded generator.
        """
        cfg = self.config
        b, n, k = self.batch_size, cfg.n_agents, cfg.n_goals
        options = dict(options or {})
        unknown = set(options) - {"agent_pos", "landmark_pos", "assignment"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; "
                             "use agent_pos, landmark_pos or assignment")
        if seed is not None:
            self.generator.manual_seed(int(seed))
        g = self.generator
        # Draw everything in a fixed order, whether or not options override it, so fixing one
        # part of the scene does not change the random draws of the others.
        pos = (torch.rand(b, n, 2, generator=g, dtype=torch.float64) * 2 - 1) * cfg.arena
        goals = (torch.rand(b, k, 2, generator=g, dtype=torch.float64) * 2 - 1) * cfg.arena
        assignment = random_assignment(b, n, k, g)
        pos = pos.to(device=self.device, dtype=self.dtype)
        goals = goals.to(device=self.device, dtype=self.dtype)
        assignment = assignment.to(self.device)
        if "agent_pos" in options:
            pos = self._batched(options["agent_pos"], (b, n, 2), "agent_pos", self.dtype)
        if "landmark_pos" in options:
            goals = self._batched(options["landmark_pos"], (b, k, 2), "landmark_pos", self.dtype)
        if "assignment" in options:
            assignment = self._batched(options["assignment"], (b, n), "assignment", torch.long)
            ok = (assignment >= 0) & (assignment < k)
            distinct = torch.sort(assignment, dim=1).values.diff(dim=1).ne(0).all()
            if not bool(ok.all()) or not bool(distinct):
                raise ValueError(
                    f"options['assignment'] must give each agent a distinct goal index in [0, {k})")
        vel = torch.zeros_like(pos)
        self._state = NavState(pos=pos, vel=vel, goals=goals, assignment=assignment, t=0)
        return observe(pos, vel), goals.clone()

    def contact(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pairwise offsets p_i - p_j [B, N, N, 2] and distances [B, N, N] (diagonal set to inf)."""
        delta = pos[:, :, None, :] - pos[:, None, :, :]
        dist = torch.sqrt(torch.sum(delta * delta, dim=-1))
        return delta, dist.masked_fill(self._eye, float("inf"))

    def collisions(self, pos: torch.Tensor) -> torch.Tensor:
        """Number of other agents overlapping each agent (distance < sum of radii)  [B, N]."""
        _, dist = self.contact(pos)
        return (dist < 2 * self.config.agent_radius).sum(dim=-1)

    def step(self, action: torch.Tensor) -> StepResult:
        """Advance every episode by one step with force commands action [B, N, 2]."""
        cfg = self.config
        s = self.state
        if s.t >= cfg.horizon:
            raise RuntimeError(f"episode is over after {cfg.horizon} steps; call reset()")
        u = torch.clamp(action.to(device=self.device, dtype=self.dtype), -1.0, 1.0) * cfg.sensitivity
        # mpe2 World.apply_environment_force: softplus penetration between every agent pair.
        delta, dist = self.contact(s.pos)
        k = cfg.contact_margin
        x = -(dist - 2 * cfg.agent_radius) / k
        penetration = torch.logaddexp(torch.zeros_like(x), x) * k  # [B, N, N]; 0 on the diagonal
        f_contact = cfg.contact_force * delta / dist.unsqueeze(-1) * penetration.unsqueeze(-1)
        force = u + f_contact.sum(dim=2)  # [B, N, 2]
        # mpe2 World.integrate_state: the position moves with the previous velocity.
        pos = s.pos + s.vel * cfg.dt
        vel = s.vel * (1 - cfg.damping) + (force / cfg.mass) * cfg.dt
        s.pos, s.vel, s.t = pos, vel, s.t + 1
        hits = self.collisions(pos)  # [B, N]
        dist_goal = torch.linalg.vector_norm(pos - assigned_goal(s.goals, s.assignment), dim=-1)
        reward = -dist_goal - cfg.collision_penalty * hits.to(self.dtype)
        return StepResult(obs=observe(pos, vel), goals=s.goals.clone(), reward=reward,
                          collisions=hits, done=s.t >= cfg.horizon)

    def goal_distance(self) -> torch.Tensor:
        """Distance of each agent to its assigned landmark now  [B, N]."""
        s = self.state
        return torch.linalg.vector_norm(s.pos - assigned_goal(s.goals, s.assignment), dim=-1)
