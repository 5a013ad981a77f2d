"""The previous `lga.env.NavEnv` (main at cf7270c, before the fused kernels), frozen for benchmarks.

benchmarks/env_throughput.py measures it side by side with today's `NavEnv`; it is not part of
the package. Everything below the module docstring of the original is verbatim.
"""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=32)
def _cached_other_agent_index(n_agents: int, device: torch.device) -> torch.Tensor:
    """`other_agent_index(n_agents)` on `device`, built once (private and read only)."""
    return other_agent_index(n_agents).to(device)


def observe(pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
    """o_i = (own velocity, own position, other agents' positions relative to i)  [B, N, obs_dim]."""
    others = _cached_other_agent_index(pos.shape[1], pos.device)  # [N, N-1]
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


# For each float element size, a dtype one element of which spans exactly an (x, y) pair.
_XY_WORD = {2: torch.int32, 4: torch.complex64, 8: torch.complex128}


def _xy_words(x: torch.Tensor) -> torch.Tensor:
    """View (x, y) pairs [..., 2] as words [..., 1], one word per pair (a copy only when x's
    strides do not allow a view).

    Only for moving data (cat, gather, copy): no arithmetic is ever done on the words, so the
    floats travel bit for bit, and those kernels then move whole pairs instead of looping over a
    trailing dimension of size 2, which is many times slower. `x.view(dtype)` turns the words
    back into floats [..., 2]. Autograd does not pass through such views: see `_tracks_grad`.
    """
    word = _XY_WORD[x.element_size()]
    try:
        return x.view(word)
    except RuntimeError:  # e.g. a transposed tensor, or odd strides on a size-1 dimension
        return x.clone(memory_format=torch.contiguous_format).view(word)


def _tracks_grad(*tensors: torch.Tensor) -> bool:
    """Whether autograd records operations on any of `tensors` (then `_xy_words` is avoided)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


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
        # The P = N (N-1) / 2 unordered agent pairs (first[p], second[p]), first < second.
        first, second = torch.triu_indices(n, n, offset=1)
        self._first = first.to(self.device)  # [P]
        self._second = second.to(self.device)  # [P]
        # Agent i's m-th other agent j (increasing j: the observation order) forms the pair
        # partner[i (N-1) + m], of which i is the first agent if i < j, else the second.
        pair_of = {(int(i), int(j)): p for p, (i, j) in enumerate(zip(first, second, strict=True))}
        others = [(i, j) for i in range(n) for j in range(n) if j != i]
        self._partner = torch.tensor([pair_of[min(i, j), max(i, j)] for i, j in others],
                                     device=self.device)  # [N (N-1)]
        is_first = torch.tensor([1.0 if i < j else -1.0 for i, j in others], dtype=dtype)
        # side[s] [N (N-1), 1, 1]: s where agent i is the pair's first agent, -s where second
        self._side = {s: (s * is_first).view(-1, 1, 1).to(self.device) for s in (1, -1)}
        self._zero = torch.zeros((), dtype=dtype, device=self.device)  # softplus(x) = logaddexp(0, x)
        # (pos, its version, delta, dist): the pair geometry of the last positions this env
        # produced, reused while the state still holds exactly that tensor, unmodified.
        self._geometry: tuple[torch.Tensor, int, torch.Tensor, torch.Tensor] | None = None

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
        The returned goals are a copy: changing them does not change the environment.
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
        delta, dist = self._pair_geometry(pos)
        self._remember_geometry(pos, delta, dist)
        return self._observe(pos, vel, delta), goals.clone()

    def contact(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pairwise offsets p_i - p_j [B, N, N, 2] and distances [B, N, N] (diagonal set to inf).

        The dense form, for inspection; `step` uses the faster per-pair `_pair_geometry`.
        """
        delta = pos[:, :, None, :] - pos[:, None, :, :]
        dist = torch.sqrt(torch.sum(delta * delta, dim=-1))
        return delta, dist.masked_fill(self._eye, float("inf"))

    def collisions(self, pos: torch.Tensor) -> torch.Tensor:
        """Number of other agents overlapping each agent (distance < sum of radii)  [B, N]."""
        _, dist = self._pair_geometry(pos)
        return self._collisions(dist)

    def _pair_geometry(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Offsets p_i - p_j [P, 2, B] and distances [P, B] of the pairs i < j; pos [B, N, 2].

        Batch-last, so every later pair operation is an elementwise kernel over rows of length B.
        The distance is mpe2's sqrt(dx^2 + dy^2) (not hypot, which may round differently).
        """
        c = self._geometry
        if c is not None and c[0] is pos and not pos.is_inference() and c[1] == pos._version:
            return c[2], c[3]
        pos_t = pos.permute(1, 2, 0).contiguous()  # [N, 2, B]
        delta = pos_t.index_select(0, self._first) - pos_t.index_select(0, self._second)
        sq = delta * delta
        dist = torch.sqrt(sq[:, 0] + sq[:, 1])  # [P, B]
        return delta, dist

    def _remember_geometry(self, pos: torch.Tensor, delta: torch.Tensor,
                           dist: torch.Tensor) -> None:
        """Keep pos's pair geometry for the next step (inference tensors have no version)."""
        self._geometry = None if pos.is_inference() else (pos, pos._version, delta, dist)

    def _per_agent(self, pair_values: torch.Tensor, sign: int) -> torch.Tensor:
        """Per-pair values v_p [P, 2, B] -> [N, N-1, 2, B]: for agent i and its m-th other agent
        j, sign * v_p if i is the pair's first agent, -sign * v_p if its second (exact)."""
        n = self.config.n_agents
        signed = pair_values.index_select(0, self._partner) * self._side[sign]
        return signed.view(n, n - 1, *pair_values.shape[1:])

    def _collisions(self, dist: torch.Tensor) -> torch.Tensor:
        """Contact counts [B, N] long from the pair distances [P, B]."""
        n = self.config.n_agents
        close = dist < 2 * self.config.agent_radius  # [P, B]
        hits = close.index_select(0, self._partner).view(n, n - 1, -1).sum(dim=1)  # [N, B]
        return hits.t().contiguous()

    def _observe(self, pos: torch.Tensor, vel: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """`observe(pos, vel)` [B, N, D], with the relative positions p_j - p_i taken from the
        pair offsets delta = p_i - p_j [P, 2, B] (the negation is exact)."""
        if _tracks_grad(pos, vel):
            return observe(pos, vel)
        b, n = pos.shape[:2]
        rel = self._per_agent(delta, -1).permute(3, 0, 1, 2)  # [B, N, N-1, 2]: p_j - p_i
        rel = rel.reshape(b, n, 2 * (n - 1))  # the one copy to the public layout
        words = torch.cat([_xy_words(vel), _xy_words(pos), _xy_words(rel)], dim=2)  # [B, N, N+1]
        return words.view(pos.dtype)  # [B, N, D]

    def step(self, action: torch.Tensor) -> StepResult:
        """Advance every episode by one step with force commands action [B, N, 2].

        The returned tensors are new (none aliases the state); `goals` is a copy of the state's.
        """
        cfg = self.config
        s = self.state
        if s.t >= cfg.horizon:
            raise RuntimeError(f"episode is over after {cfg.horizon} steps; call reset()")
        n = cfg.n_agents
        u = torch.clamp(action.to(device=self.device, dtype=self.dtype), -1.0, 1.0) * cfg.sensitivity
        # mpe2 World.apply_environment_force: softplus penetration between every agent pair, with
        # equal and opposite forces on the two agents (f_ji = -f_ij exactly).
        delta, dist = self._pair_geometry(s.pos)  # [P, 2, B], [P, B]
        k = cfg.contact_margin
        x = (2 * cfg.agent_radius - dist) / k  # = -(dist - 2 r) / k exactly
        penetration = torch.logaddexp(self._zero, x) * k  # [P, B]
        f_pair = cfg.contact_force * delta / dist[:, None] * penetration[:, None]  # [P, 2, B] on i
        f_other = self._per_agent(f_pair, 1)  # [N, N-1, 2, B]: force on i from each other j
        f_contact = f_other[:, 0]
        for m in range(1, n - 1):  # summed in increasing j, as mpe2 does; no reduction kernel
            f_contact = f_contact + f_other[:, m]  # [N, 2, B]
        force = u + f_contact.permute(2, 0, 1)  # [B, N, 2]
        # mpe2 World.integrate_state: the position moves with the previous velocity.
        pos = s.pos + s.vel * cfg.dt
        vel = s.vel * (1 - cfg.damping) + (force / cfg.mass) * cfg.dt
        s.pos, s.vel, s.t = pos, vel, s.t + 1
        delta, dist = self._pair_geometry(pos)
        self._remember_geometry(pos, delta, dist)
        hits = self._collisions(dist)  # [B, N]
        reward = -self._goal_distance(s) - cfg.collision_penalty * hits.to(self.dtype)
        return StepResult(obs=self._observe(pos, vel, delta), goals=s.goals.clone(), reward=reward,
                          collisions=hits, done=s.t >= cfg.horizon)

    def _goal_distance(self, s: NavState) -> torch.Tensor:
        """|p_i - G_{z_i}| [B, N]; the same as `goal_distance`, with a gather of whole pairs."""
        if _tracks_grad(s.goals):
            goal = assigned_goal(s.goals, s.assignment)
        else:
            words = torch.gather(_xy_words(s.goals), 1, s.assignment.unsqueeze(-1))  # [B, N, 1]
            goal = words.view(s.goals.dtype)  # [B, N, 2] = assigned_goal(goals, assignment)
        return torch.linalg.vector_norm(s.pos - goal, dim=-1)

    def goal_distance(self) -> torch.Tensor:
        """Distance of each agent to its assigned landmark now  [B, N]."""
        s = self.state
        return torch.linalg.vector_norm(s.pos - assigned_goal(s.goals, s.assignment), dim=-1)
