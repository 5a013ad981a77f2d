"""Batched multi-agent goal-conditioned navigation with mpe2 simple_spread physics.

One `NavEnv` steps B episodes at once as tensors [B, N, 2]: it draws the scenes, keeps the
state, runs a backend's physics (`lga.env.physics`) and the scenario's goal dynamics
(`lga.env.scenarios`) and records whole episodes. Two backends implement the same physics:

- "torch": `lga.env.physics.TorchPhysics`, the readable reference (any device, any float dtype,
  autograd); it is checked against Farama mpe2 1.1.1 in tests/test_env_mpe2.py.
- "numba": `lga.env.fast.NumbaPhysics`, one compiled call per step (CPU, float32 / float64).

"auto" takes numba where it can run and the torch reference elsewhere; a step whose inputs
autograd records always goes through the reference. The two backends agree within float
rounding, not to the bit: one step from the same state within 1e-5 in float32 and 1e-12 in
float64; over whole episodes contacts amplify the difference, and tests/test_env_backends.py
holds the paper's float32 episodes to 1e-4 and crowded float64 ones to 1e-9. Each backend is
deterministic: the same backend, dtype and seed give the same episodes bit for bit. The scene
(starts, landmarks, z^0) is drawn the same way for every backend and device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.env.backend import Physics, Record, TorchPhysics
from lga.env.fast import NumbaPhysics
from lga.env.physics import assigned_goal, contacts, goal_distance
from lga.env.scenarios import SCENARIO_OPTIONS, Dynamics, make_dynamics
from lga.env.schedules import batched, check_assignment

BACKENDS = ("auto", "numba", "torch")

# pi(a | o, g): obs [B, N, D], assigned goal [B, N, 2] (absolute) -> action [B, N, 2]
Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class NavState:
    """Full simulator state of B episodes. `assignment` is hidden from every learner."""

    pos: torch.Tensor  # [B, N, 2]
    vel: torch.Tensor  # [B, N, 2]
    goals: torch.Tensor  # [B, K, 2] landmark positions G^t
    assignment: torch.Tensor  # [B, N] long, z^t: index of agent i's landmark
    t: int = 0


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


@dataclass
class StepResult:
    """What one step of B episodes returns."""

    obs: torch.Tensor  # [B, N, obs_dim]
    goals: torch.Tensor  # [B, K, 2]
    reward: torch.Tensor  # [B, N]
    collisions: torch.Tensor  # [B, N] number of other agents in contact with agent i
    done: bool


def assignment_keys(n_agents: int, n_goals: int) -> int:
    """How many sort keys one episode's assignment takes (`balanced_map`): K for K >= N, N + K
    for K < N.
    """
    return n_goals if n_goals >= n_agents else n_agents + n_goals


def balanced_map(keys: torch.Tensor, n_agents: int, n_goals: int) -> torch.Tensor:
    """The assignment that sort keys [B, assignment_keys(N, K)] give. For K >= N the first N of
    their argsort: a uniformly random injective map. For K < N a uniformly random balanced map:
    the first N keys rank the agents, the other K order the goals, and the agent of rank r takes
    the (r mod K)-th goal, so every goal is held by floor(N / K) or ceil(N / K) agents and which
    goals hold one more is uniform too.

    Args:
        keys: [B, assignment_keys(N, K)] float sort keys (ties have probability zero).
        n_agents: N.
        n_goals: K.

    Returns:
        [B, N] long goal indices in [0, K).
    """
    if n_goals >= n_agents:
        return torch.argsort(keys, dim=1)[:, :n_agents]
    rank = torch.argsort(torch.argsort(keys[:, :n_agents], dim=1), dim=1)  # [B, N]
    goal_order = torch.argsort(keys[:, n_agents:], dim=1)  # [B, K]
    return torch.gather(goal_order, 1, rank % n_goals)


def random_assignment(batch: int, n_agents: int, n_goals: int,
                      generator: torch.Generator) -> torch.Tensor:
    """A uniformly random one-goal-per-agent map for each episode  [B, N] long: injective for
    K >= N (the first N of a permutation sorted by B K float64 keys drawn from the CPU
    `generator`), balanced for K < N (`balanced_map`).
    """
    keys = torch.rand(batch, assignment_keys(n_agents, n_goals), generator=generator, dtype=torch.float64)
    return balanced_map(keys, n_agents, n_goals)


def draw_scene(config: EnvConfig, batch: int, generator: torch.Generator,
               dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Starts [B, N, 2], landmarks [B, K, 2] uniform in [-arena, arena]^2 and z [B, N]
    (`random_assignment`'s: balanced where K < N), on the CPU.

    One call to the generator, in a fixed order whatever the reset options fix, so fixing one
    part of the scene does not change the others: starts, landmarks, then the sort keys (the
    CPU generator fills a tensor in order, so this is the very stream of three calls). The
    arithmetic is numpy's, which at small B costs a fraction of torch's per-call overhead.
    """
    b, n, k = batch, config.n_agents, config.n_goals
    per_episode = assignment_keys(n, k)  # K where K >= N, as before fewer goals than agents existed
    draws = torch.rand(b * (n + k) * 2 + b * per_episode, generator=generator, dtype=torch.float64).numpy()
    scene = (draws[:b * (n + k) * 2] * 2 - 1) * config.arena
    keys = draws[b * (n + k) * 2:].reshape(b, per_episode)
    if k >= n:
        assignment = torch.from_numpy(np.argsort(keys, axis=1, kind="stable")[:, :n])
    else:
        assignment = balanced_map(torch.from_numpy(keys), n, k)
    pos = torch.from_numpy(scene[:b * n * 2].reshape(b, n, 2))
    goals = torch.from_numpy(scene[b * n * 2:].reshape(b, k, 2))
    return pos.to(dtype), goals.to(dtype), assignment


def _tracks_grad(*tensors: torch.Tensor) -> bool:
    """Whether autograd records operations on any of `tensors`."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


class NavEnv:
    """B parallel episodes of N agents navigating to K landmarks, one landmark per agent.

    `backend` picks the physics: "numba" (compiled, CPU float32 / float64), "torch" (the
    reference, any device) or "auto" (numba where it runs, torch otherwise).
    """

    def __init__(self, config: EnvConfig | None = None, batch_size: int = 1,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 backend: str = "auto") -> None:
        self.config = config or EnvConfig()
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: must be at least 1")
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: choose one of {', '.join(BACKENDS)}")
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.dtype = dtype
        self.generator = torch.Generator()  # on CPU: the same seed gives the same scenes on any device
        self._state: NavState | None = None
        compiled = self.device.type == "cpu" and dtype in (torch.float32, torch.float64)
        if backend == "numba" and not compiled:
            raise ValueError("backend='numba' needs a CPU float32 / float64 environment")
        self.backend = "numba" if compiled and backend != "torch" else "torch"
        self._reference = TorchPhysics(self.config)
        self.physics: Physics = (NumbaPhysics(self.config, batch_size, dtype)
                                 if self.backend == "numba" else self._reference)
        # Scenario hook (lga.env.scenarios): how G^t and z^t evolve within an episode.
        self.dynamics = make_dynamics(self.config, batch_size, self.device, dtype)
        # Only some scenarios add to the reward (and need the goal distance for it).
        self._has_bonus = type(self.dynamics).reward_bonus is not Dynamics.reward_bonus

    @property
    def state(self) -> NavState:
        """The live simulator state of the B episodes (it holds the hidden assignment z^t).

        Raises:
            RuntimeError: before the first `reset`.
        """
        if self._state is None:
            raise RuntimeError("NavEnv.reset() must be called before stepping or reading the state")
        return self._state

    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Start B episodes; returns (obs [B, N, D] o^0, goals [B, K, 2] G^0, a copy).

        options may fix "agent_pos" [N, 2] or [B, N, 2], "landmark_pos" [K, 2] or [B, K, 2],
        and "assignment" [N] or [B, N]; anything not given is drawn from the seeded generator.
        The scenario's options (lga.env.scenarios) are "schedule" [(step, assignment), ...], which
        re-tasks the agents at given steps, and "landmark_vel" (moving scenario).

        Args:
            seed: reseeds the env's generator (and the scenario's, derived from it); None goes
                on with the generator's current stream.
            options: scripted parts of the scene, as above; None: all drawn.

        Raises:
            ValueError: an unknown option, an option of the wrong shape, or an assignment that
                is not injective into [0, K) (the scenario checks its own options likewise).
        """
        cfg = self.config
        b, n, k = self.batch_size, cfg.n_agents, cfg.n_goals
        options = dict(options or {})
        unknown = set(options) - {"agent_pos", "landmark_pos", "assignment", *SCENARIO_OPTIONS}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; "
                             f"use agent_pos, landmark_pos, assignment, {', '.join(SCENARIO_OPTIONS)}")
        if seed is not None:
            self.generator.manual_seed(int(seed))
        pos, goals, assignment = draw_scene(cfg, b, self.generator, self.dtype)
        if "agent_pos" in options:
            pos = batched(options["agent_pos"], (b, n, 2), "options['agent_pos']", self.dtype)
        if "landmark_pos" in options:
            goals = batched(options["landmark_pos"], (b, k, 2), "options['landmark_pos']", self.dtype)
        if "assignment" in options:
            assignment = batched(options["assignment"], (b, n), "options['assignment']", torch.long)
            check_assignment(assignment, k, "options['assignment']")
        if self.device.type != "cpu":
            pos, goals, assignment = (t.to(self.device) for t in (pos, goals, assignment))
        vel = torch.zeros_like(pos)
        state = NavState(pos=pos, vel=vel, goals=goals, assignment=assignment, t=0)
        self.dynamics.start(state, seed, options)  # scenario hook: its draws, a schedule's z^0
        self._state = state
        return self.physics.observe(pos, vel), state.goals.clone()

    def collisions(self, pos: torch.Tensor) -> torch.Tensor:
        """Number of other agents overlapping each agent (distance < sum of radii)  [B, N] long,
        for positions [B, N, 2] of any B (the state is not read or changed).
        """
        return contacts(pos, self.config)

    def step(self, action: torch.Tensor) -> StepResult:
        """Advance every episode by one step with force commands action [B, N, 2].

        The returned tensors are new (none aliases the state); `goals` is a copy of the state's.

        Args:
            action: [B, N, 2] force commands u, clipped to [-1, 1].

        Returns:
            The observation o^{t+1}, the goals G^{t+1}, the reward r^t [B, N] (minus the distance
            to the goal acted on, minus collision_penalty per contact, plus a scenario's bonus),
            contact counts [B, N], and whether the horizon is reached.

        Raises:
            RuntimeError: before `reset`, or once the horizon's steps are done.
            ValueError: an action not of shape [B, N, 2].
        """
        s = self.state
        if s.t >= self.config.horizon:
            raise RuntimeError(f"episode is over after {self.config.horizon} steps; call reset()")
        expected = (self.batch_size, self.config.n_agents, 2)
        if tuple(action.shape) != expected:  # torch would broadcast [N, 2]
            raise ValueError(f"action has shape {tuple(action.shape)}; expected {expected}")
        action = action.to(device=self.device, dtype=self.dtype)
        tracked = _tracks_grad(action, s.pos, s.vel, s.goals)
        physics = self._reference if tracked else self.physics
        out = physics.step(s.pos, s.vel, action, s.goals, s.assignment)
        s.pos, s.vel, s.t = out.pos, out.vel, s.t + 1
        reward = out.reward
        if self._has_bonus:  # scenario hook: relay's arrivals, from the distance after the move
            bonus = self.dynamics.reward_bonus(goal_distance(s.pos, s.goals, s.assignment))
            if bonus is not None:
                reward = reward + bonus
        self.dynamics.advance(s)  # scenario hook: z^{t+1}, then G^{t+1} (lga.env.scenarios)
        return StepResult(obs=out.obs, goals=s.goals.clone(), reward=reward,
                          collisions=out.contacts, done=s.t >= self.config.horizon)

    def goal_distance(self) -> torch.Tensor:
        """|p_i - G_{z_i}| of the current state  [B, N]."""
        s = self.state
        return goal_distance(s.pos, s.goals, s.assignment)

    @torch.no_grad()
    def rollout_episode(self, policy: Policy, seed: int | None = None,
                        options: dict[str, Any] | None = None, noise: float = 0.0,
                        noise_generator: torch.Generator | None = None) -> Trajectories:
        """Reset, then run the policy following z^t for a whole episode in every slot.

        Per step: a = clip(policy(o, G_z) + noise * eps, -1, 1), eps ~ N(0, I) drawn in float64
        from `noise_generator` (default: the env's generator), then a step. Where the goals and
        the assignment stay fixed (the static scenario without a schedule), each step is the
        backend's `recorder`, writing straight into the (time-major) records, which at small B
        saves most of a step's cost; otherwise each goes through `step`, recording G^t and z^t.
        Either way the results equal `lga.env.rollout.rollout_stepwise`'s bit for bit.

        Args:
            policy: (obs [B, N, D], assigned goal [B, N, 2] absolute) -> action [B, N, 2].
            seed: passed to `reset`.
            options: passed to `reset`.
            noise: standard deviation of the Gaussian action noise (0: none).
            noise_generator: where the noise is drawn from; None: the env's generator.

        Returns:
            The B episodes, batch first, with the executed (noisy, clipped) actions, recorded
            in the environment's dtype, and the hidden z^t (evaluation only).

        Raises:
            ValueError: the policy returns an action of another shape.
        """
        cfg = self.config
        obs0, goals = self.reset(seed=seed, options=options)
        s = self.state
        b, n, k, h, d = self.batch_size, cfg.n_agents, cfg.n_goals, cfg.horizon, cfg.obs_dim

        def empty(*shape: int, dtype: torch.dtype = self.dtype) -> torch.Tensor:
            return torch.empty(shape, dtype=dtype, device=self.device)

        record = Record(obs=empty(h + 1, b, n, d), action=empty(h, b, n, 2),
                        pos=empty(h + 1, b, n, 2), vel=s.vel.clone(), reward=empty(h, b, n),
                        contacts=empty(h, b, n, dtype=torch.long))
        record.obs[0], record.pos[0] = obs0, s.pos
        gen = noise_generator if noise_generator is not None else self.generator
        static = type(self.dynamics) is Dynamics and (options or {}).get("schedule") is None
        if static:
            goal = assigned_goal(goals, s.assignment)  # [B, N, 2]: G_{z_i}, fixed
            record_step = self.physics.recorder(record, s.goals, s.assignment)
        else:  # G^t and z^t as the agents see them at step t
            goals_rec, z_rec = empty(h, b, k, 2), empty(h, b, n, dtype=torch.long)
        obs_t = record.obs.unbind(0)
        for t in range(h):
            if not static:
                goals_rec[t], z_rec[t] = s.goals, s.assignment
                goal = self.dynamics.acting_goal(s, assigned_goal(s.goals, s.assignment))
            action = policy(obs_t[t], goal)
            if noise > 0:
                eps = torch.randn(action.shape, generator=gen, dtype=torch.float64)
                action = action + noise * eps.to(device=action.device, dtype=action.dtype)
            if action.shape != s.pos.shape:
                raise ValueError(f"the policy's action has shape {tuple(action.shape)}; "
                                 f"expected {tuple(s.pos.shape)}")
            if static:
                record_step(t, action)
                continue
            record.action[t] = action = torch.clamp(action.to(device=self.device, dtype=self.dtype), -1, 1)
            out = self.step(action)
            record.reward[t], record.contacts[t], record.pos[t + 1] = out.reward, out.collisions, s.pos
            record.obs[t + 1] = out.obs
        if static:  # the state owns its tensors, not views of the record
            s.pos, s.vel, s.t = record.pos[h].clone(), record.vel, h

        def batch_first(x: torch.Tensor) -> torch.Tensor:
            return x.transpose(0, 1).contiguous()

        if static:
            goals_bf = goals.unsqueeze(1).expand(b, h, k, 2).contiguous()
            z_bf = s.assignment.unsqueeze(1).expand(b, h, n).contiguous()
        else:
            goals_bf, z_bf = batch_first(goals_rec), batch_first(z_rec)
        return Trajectories(
            observations=batch_first(record.obs[:h]), actions=batch_first(record.action),
            goals=goals_bf, rewards=batch_first(record.reward),
            collisions=batch_first(record.contacts), assignments=z_bf,
            positions=batch_first(record.pos), final_distance=self.goal_distance())
