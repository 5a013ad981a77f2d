"""Batched multi-agent goal-conditioned navigation with mpe2 simple_spread physics.

One `NavEnv` steps B episodes at once as tensors `[B, N, 2]`, on any torch device. The
physics reproduces Farama mpe2 1.1.1 `simple_spread_v3` step for step (see tests/test_env_mpe2.py).

Native action: a 2-D force command u in [-1, 1]^2. mpe2's continuous action is
a = [no_op, left, right, down, up] in [0, 1]^5 with force (a[2] - a[1], a[4] - a[3]) * 5, so
u corresponds exactly to a = [0, max(-u_x, 0), max(u_x, 0), max(-u_y, 0), max(u_y, 0)]
(`to_mpe2_action`). Actions outside [-1, 1] are clipped, as mpe2's ClipOutOfBoundsWrapper does.

Two implementations of one step, with bit-identical results (tests/test_env.py):

- "numba" (CPU, float32 / float64; the default there): `lga.env.kernels` fuses a step into two
  compiled passes (forces and integration; contacts, reward and observation) around torch's
  sqrt and softplus, which stay in torch because their results are not correctly rounded
  (see there); small batches run the whole step in one call. Large batches go through in
  chunks that stay in cache. `NavEnv.rollout_episode` runs a whole episode with a policy,
  writing straight into the recorded trajectories, which removes the per-step overhead at
  small B (and `lga.env.rollout.rollout` goes through it).
- "torch" (any device, and whenever autograd records the inputs): torch ops on a batch-last
  scratch copy of the positions, [N, 2, B], where every pair quantity is a row of length B, over
  the N (N-1) / 2 unordered pairs i < j. Moves of whole (x, y) pairs in the public layout (the
  goal gather, the observation) go through a view in which one element spans one pair
  (`_xy_words`), which is pure data movement and bit exact. The pair geometry of the positions a
  step produces is kept for the next step's contact forces, for as long as the state holds that
  very tensor unmodified (checked through its version counter). The contact forces on an agent
  are summed in increasing j (mpe2's order).

Many agents: `scaled_env_config(N)` grows the arena and the horizon with N (the paper's fixed
arena stays the default of EnvConfig).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.env.scenarios import SCENARIO_OPTIONS, Dynamics, make_dynamics


@dataclass
class NavState:
    """Full simulator state of B episodes. `assignment` is hidden from every learner."""

    pos: torch.Tensor  # [B, N, 2]
    vel: torch.Tensor  # [B, N, 2]
    goals: torch.Tensor  # [B, K, 2] landmark positions G^t
    assignment: torch.Tensor  # [B, N] long, z^t: index of agent i's landmark
    t: int = 0


# pi(a | o, g): obs [B, N, D], assigned goal [B, N, 2] (absolute) -> action [B, N, 2]
Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

BACKENDS = ("auto", "numba", "torch")
PAPER_AGENTS = 3  # the paper's arena [-1, 1]^2 and horizon 25 are for N = 3 agents


def scaled_env_config(n_agents: int, n_goals: int | None = None, **overrides: Any) -> EnvConfig:
    """The many-agent setting: the paper's task with an arena and a horizon that grow with N.

    The half-side grows as sqrt(N / 3), so agents (and, for K = N, landmarks) are as dense as in
    the paper's N = 3 arena [-1, 1]^2; the horizon grows with the side, 25 sqrt(N / 3) steps
    rounded up, so an agent at full speed (about 0.2 units per step) can cross the same share of
    the arena as in the paper. N <= 3 gives the paper's arena and horizon exactly. Why both, by
    measurement (benchmarks/expert_quality.py --vs-agents, PD expert, noise 0.1, 1000 episodes):
    in the fixed arena the expert's success falls to 0.57 at N = 10 and 0.03 at N = 50
    (crowding); scaling only the arena still leaves 0.83 at N = 10 and 0.35 at N = 50 with 25
    steps (distance); with both, 0.95 at N = 10, 20 and 50, with 0.05 colliding pairs per
    agent-step (0.03 at N = 3). `overrides` set any other EnvConfig field.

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


def to_mpe2_action(u: np.ndarray) -> np.ndarray:
    """Map our native force command [..., 2] in [-1, 1] to mpe2's continuous action [..., 5].

    Args:
        u: [..., 2] force commands; values outside [-1, 1] are clipped first, as the env does.

    Returns:
        [..., 5] = [no_op 0, left max(-u_x, 0), right max(u_x, 0), down max(-u_y, 0),
        up max(u_y, 0)], each in [0, 1].
    """
    u = np.clip(u, -1.0, 1.0)
    zero = np.zeros_like(u[..., 0])
    return np.stack(
        [zero, np.maximum(-u[..., 0], 0), np.maximum(u[..., 0], 0),
         np.maximum(-u[..., 1], 0), np.maximum(u[..., 1], 0)],
        axis=-1,
    )


def other_agent_index(n_agents: int) -> torch.Tensor:
    """[N, N-1] indices of the other agents of each agent, in increasing order.

    Args:
        n_agents: N.

    Returns:
        [N, N-1] long on the CPU: row i is 0..N-1 without i (the observation's order of others).
    """
    idx = torch.arange(n_agents)
    return torch.stack([idx[idx != i] for i in range(n_agents)])


@functools.lru_cache(maxsize=32)
def _cached_other_agent_index(n_agents: int, device: torch.device) -> torch.Tensor:
    """`other_agent_index(n_agents)` on `device`, built once (private and read only)."""
    return other_agent_index(n_agents).to(device)


def observe(pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
    """o_i = (own velocity, own position, other agents' positions relative to i)  [B, N, obs_dim].

    Args:
        pos: [B, N, 2] agent positions.
        vel: [B, N, 2] agent velocities.

    Returns:
        [B, N, 4 + 2 (N-1)]: v_i, p_i, then p_j - p_i for j != i in increasing j.
    """
    others = _cached_other_agent_index(pos.shape[1], pos.device)  # [N, N-1]
    rel = pos[:, others, :] - pos[:, :, None, :]  # [B, N, N-1, 2]
    return torch.cat([vel, pos, rel.flatten(2)], dim=-1)


def obs_position(obs: torch.Tensor) -> torch.Tensor:
    """The agent's own absolute position inside an observation [..., obs_dim] -> [..., 2].

    Args:
        obs: [..., obs_dim] observations in lga's layout (velocity first, then position).

    Returns:
        [..., 2] view obs[..., 2:4].
    """
    return obs[..., 2:4]


def policy_input(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Input of pi(a | o, g): the observation and the goal relative to the agent.

    A relative goal makes "go to g" translation invariant, which a small MLP learns far more
    easily than absolute coordinates. obs [..., D], goal [..., 2] absolute -> [..., D + 2].

    Args:
        obs: [..., D] observations in lga's layout (the position at [2:4]).
        goal: [..., 2] absolute goal positions, broadcastable with obs[..., :2].

    Returns:
        [..., D + 2]: obs, then g - p_i.
    """
    return torch.cat([obs, goal - obs_position(obs)], dim=-1)


def all_goal_inputs(obs: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Policy inputs for every (agent, candidate goal) pair.

    obs [..., N, D], goals [..., K, 2] -> [..., N, K, D + 2].

    Args:
        obs: [..., N, D] observations in lga's layout.
        goals: [..., K, 2] absolute candidate goals, the same leading dimensions as obs.

    Returns:
        [..., N, K, D + 2]: row (i, k) is policy_input(o_i, G_k).
    """
    n, k = obs.shape[-2], goals.shape[-2]
    obs_nk = obs.unsqueeze(-2).expand(*obs.shape[:-1], k, obs.shape[-1])
    goals_nk = goals.unsqueeze(-3).expand(*goals.shape[:-2], n, k, 2)
    return policy_input(obs_nk, goals_nk)


def assigned_goal(goals: torch.Tensor, assignment: torch.Tensor) -> torch.Tensor:
    """G_{z_i}: goals [..., K, 2], assignment [..., N] -> [..., N, 2].

    Args:
        goals: [..., K, 2] goal positions.
        assignment: [..., N] long goal indices in [0, K) (z_i).

    Returns:
        [..., N, 2]: agent i's goal.
    """
    idx = assignment.unsqueeze(-1).expand(*assignment.shape, 2)
    return torch.gather(goals, -2, idx)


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
    K >= N, balanced for K < N (`balanced_map`).

    Args:
        batch: B episodes.
        n_agents: N.
        n_goals: K.
        generator: the CPU generator the float64 sort keys are drawn from (`assignment_keys`).

    Returns:
        [B, N] long goal indices in [0, K) per row, distinct where K >= N.
    """
    keys = torch.rand(batch, assignment_keys(n_agents, n_goals), generator=generator, dtype=torch.float64)
    return balanced_map(keys, n_agents, n_goals)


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


def _numba_kernels() -> Any:
    """The compiled step kernels, or None where numba cannot be imported."""
    try:
        from lga.env import kernels
    except ImportError:  # pragma: no cover - numba is a dependency; this keeps the torch path usable
        return None
    return kernels


HUGE_PAGE_BYTES = 4 << 20  # numpy advises the kernel to back allocations this large with huge pages


def _empty(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device | str = "cpu") -> torch.Tensor:
    """torch.empty, with a large CPU buffer taken from numpy's allocator, which asks Linux for
    transparent huge pages (madvise): a fresh [B, N, D] observation or a rollout's records are
    written once, and at 4 KiB per page fault the faults cost as much as the writes (measured:
    N = 20, B = 16 384, a step 62 -> 35 ms). The values are the same either way.
    """
    if torch.device(device).type != "cpu" or math.prod(shape) * dtype.itemsize < HUGE_PAGE_BYTES:
        return torch.empty(shape, dtype=dtype, device=device)
    return torch.from_numpy(np.empty(shape, dtype=torch.empty((), dtype=dtype).numpy().dtype))


def _np(t: torch.Tensor) -> np.ndarray:
    """A numpy view of a CPU tensor (autograd does not record the kernels' use of it)."""
    return (t.detach() if t.requires_grad else t).numpy()


def _words(t: torch.Tensor) -> np.ndarray:
    """A contiguous CPU float tensor [..., 2m] as a numpy view of m complex (x, y) words
    [..., m], or [...] where m = 1.
    """
    a = _np(t)
    words = a.view(np.complex64 if a.dtype == np.float32 else np.complex128)
    return words.reshape(words.shape[:-1]) if a.shape[-1] == 2 else words


@functools.cache
def _small_batch_sqrt(n_agents: int, dtype: str) -> int:
    """MKL's sqrt address for `kernels.small_step_kernel` at N agents in `dtype`, once its
    one-call step (and reset) proved bit-identical to the four-pass step on a crowded probe
    scene; 0 where it is not available or not identical (then the four-pass step is used).
    """
    k = _numba_kernels()
    np_dtype = np.dtype(dtype)
    address = k.mkl_sqrt_address(np_dtype) if k is not None else 0
    if not address:
        return 0
    p_count = max(n_agents * (n_agents - 1) // 2, 1)
    b = max(1, (k.scalar_softplus_limit(np_dtype) - 1) // p_count)
    rng = np.random.default_rng(0)
    pos = (rng.uniform(-0.3, 0.3, (b, n_agents, 2)) + rng.uniform(-1, 1, (b, 1, 2))).astype(np_dtype)
    vel = rng.uniform(-1, 1, (b, n_agents, 2)).astype(np_dtype)
    goals = rng.uniform(-1, 1, (b, n_agents + 1, 2)).astype(np_dtype)
    z = np.stack([rng.permutation(n_agents + 1)[:n_agents] for _ in range(b)]).astype(np.int64)
    params = np.array([5.0, 1e-3, 100.0, 0.1, 0.75, 1.0, 0.3, 1.0], dtype=np_dtype)
    d = 4 + 2 * (n_agents - 1)
    words = np.complex64 if np_dtype == np.float32 else np.complex128

    def wv(a: np.ndarray) -> np.ndarray:
        return a.view(words).reshape(a.shape[:-1]) if a.shape[-1] == 2 else a.view(words)

    def run(one_call: bool) -> list[np.ndarray]:
        rows = [np.empty((4, n_agents, b), np_dtype) for _ in range(2)]
        dist, soft = np.empty((p_count, b), np_dtype), np.empty((p_count, b), np_dtype)
        out = [np.zeros((b, n_agents, d), np_dtype), np.zeros((b, n_agents), np_dtype),
               np.zeros((b, n_agents), np.int64)]
        dist_t, soft_t = torch.from_numpy(dist), torch.from_numpy(soft)
        zero = torch.zeros((), dtype=dist_t.dtype)
        if one_call:
            k.small_reset_kernel(wv(pos), wv(vel), rows[0], dist, soft, params, 64, wv(goals), z,
                                 wv(out[0]), out[1], out[2], address)
        else:
            k.load_state_kernel(wv(pos), wv(vel), rows[0])
            k.squared_distance_kernel(rows[0], dist)
            torch.sqrt(dist_t, out=dist_t)
            k.finish_kernel(rows[0], dist, wv(goals), z, params, 64, False, wv(out[0]), out[1],
                            out[2], soft)
            torch.logaddexp(zero, soft_t, out=soft_t)
        record = [o.copy() for o in out] + [dist.copy(), soft.copy()]
        for step in range(3):
            action = rng.uniform(-1.3, 1.3, (b, n_agents, 2)).astype(np_dtype) if not one_call \
                else actions[step]
            if not one_call:
                actions.append(action)
            new_pos, new_vel, act = (np.empty((b, n_agents, 2), np_dtype) for _ in range(3))
            if one_call:
                k.small_step_kernel(rows[0], action, dist, soft, params, 64, rows[1], wv(new_pos),
                                    wv(new_vel), wv(act), wv(goals), z, wv(out[0]), out[1],
                                    out[2], address)
            else:
                k.force_kernel(rows[0], action, dist, soft, params, 64, rows[1], wv(new_pos),
                               wv(new_vel), wv(act), dist)
                torch.sqrt(dist_t, out=dist_t)
                k.finish_kernel(rows[1], dist, wv(goals), z, params, 64, True, wv(out[0]), out[1],
                                out[2], soft)
                torch.logaddexp(zero, soft_t, out=soft_t)
            rows.reverse()
            record += [o.copy() for o in out] + [dist.copy(), soft.copy(), new_pos, new_vel, act]
        return record

    actions: list[np.ndarray] = []
    four_pass, one_call = run(False), run(True)
    same = all(a.tobytes() == c.tobytes() for a, c in zip(four_pass, one_call, strict=True))
    return address if same else 0


class _Chunk:
    """The fused step's buffers for the episodes lo .. hi - 1 (W = hi - lo of them): two pair
    buffers [P, W], "dist" (the squared distances until torch's sqrt turns them, in place, into
    distances) and "softplus" (x = (2 r - d) / margin until torch turns it into softplus(x)),
    and two batch-last state rows [4, N, W] of (x, y, v_x, v_y), the current one first.
    """

    def __init__(self, lo: int, hi: int, n_agents: int, dtype: torch.dtype) -> None:
        self.lo, self.hi = lo, hi
        p_count = max(n_agents * (n_agents - 1) // 2, 1)
        self.pairs = {name: torch.empty((p_count, hi - lo), dtype=dtype)
                      for name in ("dist", "softplus")}
        self.pairs_np = {name: t.numpy() for name, t in self.pairs.items()}
        word = self.pairs_np["dist"].dtype
        self.rows = [np.empty((4, n_agents, hi - lo), dtype=word) for _ in range(2)]

    def sqrt(self) -> None:
        """Squared pair distances -> distances, with torch's sqrt (in place)."""
        torch.sqrt(self.pairs["dist"], out=self.pairs["dist"])

    def softplus(self, kernels: Any, zero: torch.Tensor, vector: int) -> None:
        """Softplus(x) = logaddexp(0, x) in the softplus buffer (in place), bit for bit as
        one torch call over it on one thread. Where the buffer is long, torch sees only the
        elements whose softplus is not exactly 0 (`kernels.compact_kernel`), gathered into
        whole SIMD vectors (`vector` elements; 0 where unknown), and, apart, the buffer's last
        numel % vector elements, which torch's loop computes one by one.
        """
        x = self.pairs["softplus"]
        numel = x.numel()
        if vector == 0 or numel < 4096:
            torch.logaddexp(zero, x, out=x)
            return
        if not hasattr(self, "values"):
            self.values = torch.empty(numel + vector, dtype=x.dtype)
            self.index = np.empty(numel, dtype=np.int64)
        body = numel - numel % vector
        floor = kernels.SOFTPLUS_ZERO_BELOW[self.pairs_np["softplus"].dtype]
        count = kernels.compact_kernel(self.pairs_np["softplus"], body, floor, self.values.numpy(),
                                       self.index)
        padded = -(-count // vector) * vector
        values = self.values[:padded]
        values[count:] = 0
        torch.logaddexp(zero, values, out=values)
        kernels.scatter_kernel(self.values.numpy(), self.index, count, self.pairs_np["softplus"])
        if body < numel:
            tail = x.view(-1)[body:]
            torch.logaddexp(zero, tail, out=tail)


class NavEnv:
    """B parallel episodes of N agents navigating to K landmarks, one landmark per agent.

    `backend` picks the step implementation: "numba" (fused CPU kernel), "torch" (any device) or
    "auto" (numba on the CPU for float32 / float64, torch otherwise); the results are the same
    bit for bit.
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
        cfg = self.config
        n = cfg.n_agents
        fusable = self.device.type == "cpu" and dtype in (torch.float32, torch.float64)
        kernels = _numba_kernels() if backend != "torch" and fusable else None
        if backend == "numba" and kernels is None:
            raise ValueError("backend='numba' needs numba and a CPU float32 / float64 environment")
        self.backend = "numba" if kernels is not None else "torch"
        self._kernels: Any = kernels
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
        # torch backend: (pos, its version, delta, dist), the pair geometry of the last positions
        # this env produced, reused while the state still holds exactly that tensor, unmodified.
        self._geometry: tuple[torch.Tensor, int, torch.Tensor, torch.Tensor] | None = None
        # Scenario hook (lga.env.scenarios): how G^t and z^t evolve within an episode.
        self.dynamics = make_dynamics(self.config, batch_size, self.device, dtype)
        # Only some scenarios add to the reward (and need the goal distance for it).
        self._has_bonus = type(self.dynamics).reward_bonus is not Dynamics.reward_bonus
        if kernels is not None:
            self._params = np.array(  # the kernels' constants, in the state's dtype (lga.env.kernels)
                [cfg.sensitivity, cfg.contact_margin, cfg.contact_force, cfg.dt, 1 - cfg.damping,
                 cfg.mass, 2 * cfg.agent_radius, cfg.collision_penalty],
                dtype=torch.empty((), dtype=dtype).numpy().dtype)
            self._tile = kernels.tile_size(n, batch_size)
            self._chunks = [_Chunk(lo, hi, n, dtype) for lo, hi in
                            kernels.chunks(n, cfg.obs_dim, batch_size, self._params.itemsize)]
            # The state (pos, vel) whose batch-last rows and pair buffers the chunks hold.
            self._synced_with: tuple[torch.Tensor, int, torch.Tensor, int] | None = None
            word = np.complex64 if dtype == torch.float32 else np.complex128
            self._action_scratch = np.empty((batch_size, n), dtype=word)
            self._reward_scratch = np.empty((batch_size, n), dtype=self._params.dtype)
            self._hits_scratch = np.empty((batch_size, n), dtype=np.int64)
            # Small batches: a whole step in one call (kernels.small_step_kernel), where that
            # gives torch's results: one chunk, softplus in torch's scalar loop, MKL found, and
            # the check against the four-pass step passed.
            p_count = max(n * (n - 1) // 2, 1)
            small = (len(self._chunks) == 1
                     and p_count * batch_size < kernels.scalar_softplus_limit(self._params.dtype))
            self._sqrt_address = _small_batch_sqrt(n, self._params.dtype.str) if small else 0
            self._vector = kernels.scalar_softplus_limit(self._params.dtype)  # torch's loop step

    @property
    def state(self) -> NavState:
        """The live simulator state of the B episodes (it holds the hidden assignment z^t).

        Raises:
            RuntimeError: before the first `reset`.
        """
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
        The scenario's options (lga.env.scenarios) are "schedule" [(step, assignment), ...], which
        re-tasks the agents at given steps, and "landmark_vel" (moving scenario).
        The returned goals are a copy: changing them does not change the environment.

        Args:
            seed: reseeds the env's generator (and the scenario's, derived from it); None goes
                on with the generator's current stream.
            options: scripted parts of the scene, as above; None: all drawn.

        Returns:
            (obs [B, N, D] o^0, goals [B, K, 2] G^0).

        Raises:
            ValueError: an unknown option, an option of the wrong shape, or an assignment with
                an index outside [0, K) (the scenario checks its own options likewise).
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
        g = self.generator
        # Draw everything in a fixed order, whether or not options override it, so fixing one
        # part of the scene does not change the random draws of the others: starts [B, N, 2],
        # landmarks [B, K, 2], then the assignment's sort keys (K per episode where K >= N), in
        # one call (the CPU generator fills a tensor in order: the very stream of three calls).
        keys_per_episode = assignment_keys(n, k)
        draws = torch.rand(b * (n + k) * 2 + b * keys_per_episode, generator=g, dtype=torch.float64)
        pos, goals = torch.empty((b, n, 2), dtype=self.dtype), torch.empty((b, k, 2), dtype=self.dtype)
        assignment = torch.empty((b, n), dtype=torch.long)
        if self.backend != "numba" or k < n or not self._kernels.scene_kernel(
                draws.numpy(), float(cfg.arena), pos.numpy(), goals.numpy(), assignment.numpy()):
            scene = (draws[:b * (n + k) * 2] * 2 - 1) * cfg.arena
            pos = scene[:b * n * 2].view(b, n, 2).to(device=self.device, dtype=self.dtype)
            goals = scene[b * n * 2:].view(b, k, 2).to(device=self.device, dtype=self.dtype)
            keys = draws[b * (n + k) * 2:].view(b, keys_per_episode)
            assignment = balanced_map(keys, n, k).to(self.device)  # = random_assignment
        if "agent_pos" in options:
            pos = self._batched(options["agent_pos"], (b, n, 2), "agent_pos", self.dtype)
        if "landmark_pos" in options:
            goals = self._batched(options["landmark_pos"], (b, k, 2), "landmark_pos", self.dtype)
        if "assignment" in options:
            assignment = self._batched(options["assignment"], (b, n), "assignment", torch.long)
            if not bool(((assignment >= 0) & (assignment < k)).all()):
                raise ValueError(f"options['assignment'] must give each agent a goal index in [0, {k})")
        vel = torch.zeros_like(pos)
        state = NavState(pos=pos, vel=vel, goals=goals, assignment=assignment, t=0)
        self.dynamics.start(state, seed, options)  # scenario hook: its draws, a schedule's z^0
        self._state = state
        if self.backend == "numba" and not _tracks_grad(pos):
            obs = _empty((b, n, cfg.obs_dim), self.dtype)
            if self._sqrt_address:
                c = self._chunks[0]
                self._kernels.small_reset_kernel(
                    _words(pos), _words(vel), c.rows[0], c.pairs_np["dist"], c.pairs_np["softplus"],
                    self._params, self._tile, _words(state.goals.contiguous()),
                    _np(state.assignment.contiguous()), _words(obs), self._reward_scratch,
                    self._hits_scratch, self._sqrt_address)
            else:
                self._load(pos, vel)
                self._show(_words(obs), self._reward_scratch, self._hits_scratch, with_reward=False)
            self._mark_synced(pos, vel)
            return obs, state.goals.clone()
        delta, dist = self._pair_geometry(pos)
        self._remember_geometry(pos, delta, dist)
        return self._observe(pos, vel, delta), state.goals.clone()

    def collisions(self, pos: torch.Tensor) -> torch.Tensor:
        """Number of other agents overlapping each agent (distance < sum of radii)  [B, N].

        Args:
            pos: [B, N, 2] positions (any B; the state is not read or changed).

        Returns:
            [B, N] long contact counts.
        """
        if self.backend == "numba" and pos.device.type == "cpu" and pos.dtype == self.dtype:
            b, n = pos.shape[:2]
            rows = np.empty((4, n, b), dtype=self._params.dtype)
            self._kernels.load_state_kernel(_words(pos), _words(pos), rows)
            sq = torch.empty((max(n * (n - 1) // 2, 1), b), dtype=self.dtype)
            self._kernels.squared_distance_kernel(rows, sq.numpy())
            hits = torch.empty((b, n), dtype=torch.long)
            self._kernels.contact_kernel(torch.sqrt(sq).numpy(), self._params,
                                         np.empty_like(sq.numpy()), hits.numpy())
            return hits
        _, dist = self._pair_geometry(pos)
        return self._collisions(dist)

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
        if tuple(action.shape) != expected:  # both backends: torch would broadcast [N, 2]
            raise ValueError(f"action has shape {tuple(action.shape)}; expected {expected}")
        if self.backend == "numba" and not _tracks_grad(action, s.pos, s.vel, s.goals):
            return self._step_numba(action)
        return self._step_torch(action)

    # --- the fused (numba) implementation -------------------------------------------------

    def _load(self, pos: torch.Tensor, vel: torch.Tensor) -> None:
        """Fill each chunk's current rows and pair distances from pos, vel [B, N, 2]; the
        sqrt is torch's (see `lga.env.kernels`).
        """
        pos_w, vel_w = _words(pos.contiguous()), _words(vel.contiguous())
        for c in self._chunks:
            self._kernels.load_state_kernel(pos_w[c.lo:c.hi], vel_w[c.lo:c.hi], c.rows[0])
            self._kernels.squared_distance_kernel(c.rows[0], c.pairs_np["dist"])
            c.sqrt()

    def _show(self, obs: np.ndarray, reward: np.ndarray, hits: np.ndarray,
              with_reward: bool) -> None:
        """Observation, contacts (and reward) of the current rows, whose pair distances are in
        the dist buffers; then softplus(x) of those pairs for the next step's forces.
        """
        s = self.state
        goals_w, z = _words(s.goals.contiguous()), _np(s.assignment.contiguous())
        for c in self._chunks:
            self._kernels.finish_kernel(
                c.rows[0], c.pairs_np["dist"], goals_w[c.lo:c.hi], z[c.lo:c.hi], self._params,
                self._tile, with_reward, obs[c.lo:c.hi], reward[c.lo:c.hi], hits[c.lo:c.hi],
                c.pairs_np["softplus"])
        self._softplus(per_chunk=False)

    def _softplus(self, per_chunk: bool) -> None:
        """softplus(x) = logaddexp(0, x) of every chunk's x buffer, bit for bit as one torch
        call over the [P, B] buffer of the torch formulation gives it: torch's value depends
        on where an element falls in its loop (vectorised part or tail, per thread). With one
        thread and chunks a multiple of 64 wide (`kernels.chunks`) every element is in the
        vectorised part either way, so each chunk may go alone (per_chunk); otherwise the
        chunks' x are laid out as [P, B] for one call.
        """
        one_thread = torch.get_num_threads() == 1
        if len(self._chunks) == 1 or (per_chunk and one_thread):
            for c in self._chunks:
                c.softplus(self._kernels, self._zero, self._vector if one_thread else 0)
        else:
            x = torch.cat([c.pairs["softplus"] for c in self._chunks], 1)  # [P, B]
            torch.logaddexp(self._zero, x, out=x)
            for c in self._chunks:
                c.pairs["softplus"].copy_(x[:, c.lo:c.hi])

    def _mark_synced(self, pos: torch.Tensor, vel: torch.Tensor) -> None:
        """Record that the rows and pair buffers hold the state (pos, vel). Not for inference
        tensors, which have no version counter to detect a later change.
        """
        if pos.is_inference() or vel.is_inference():
            self._synced_with = None
        else:
            self._synced_with = (pos, pos._version, vel, vel._version)

    def _sync(self, pos: torch.Tensor, vel: torch.Tensor) -> None:
        """Make the rows and pair buffers those of (pos, vel), unless they already are."""
        c = self._synced_with
        if (c is not None and c[0] is pos and c[2] is vel and not pos.is_inference()
                and not vel.is_inference() and c[1] == pos._version and c[3] == vel._version):
            return
        self._load(pos, vel)
        for chunk in self._chunks:
            self._kernels.contact_kernel(chunk.pairs_np["dist"], self._params,
                                         chunk.pairs_np["softplus"], self._hits_scratch[chunk.lo:chunk.hi])
        self._softplus(per_chunk=False)
        self._mark_synced(pos, vel)

    def _stepper(self, goals: np.ndarray, assignment: np.ndarray) -> Callable[..., None]:
        """A function (action, pos_out, vel_out, act_out, obs_out, reward_out, hits_out) doing one
        fused step from the current rows, for the scene with goals [B, K] (xy words) and
        assignment [B, N] (numpy views).

        It takes the (unclipped) action [B, N, 2] and writes the new state pos_out, vel_out, the
        clipped action and what the new state shows (all [B, ...] numpy views, xy words where
        pairs), and makes the new state current. A large batch goes through chunk by chunk, all
        passes per chunk, so that a chunk's data stays in cache between them
        (`kernels.chunks`). Everything it needs is bound once: at small B a step is mostly
        call overhead.
        """
        kernels, vector = self._kernels, self._vector
        force, finish = kernels.force_kernel, kernels.finish_kernel
        params, tile, zero = self._params, self._tile, self._zero
        sqrt = torch.sqrt
        if len(self._chunks) == 1:
            c = self._chunks[0]
            dist_t = c.pairs["dist"]
            dist, softplus, rows = c.pairs_np["dist"], c.pairs_np["softplus"], c.rows
            if self._sqrt_address:
                small, address = self._kernels.small_step_kernel, self._sqrt_address

                def step_small(action: np.ndarray, pos_out: np.ndarray, vel_out: np.ndarray,
                               act_out: np.ndarray, obs_out: np.ndarray, reward_out: np.ndarray,
                               hits_out: np.ndarray) -> None:
                    small(rows[0], action, dist, softplus, params, tile, rows[1], pos_out, vel_out,
                          act_out, goals, assignment, obs_out, reward_out, hits_out, address)
                    rows.reverse()

                return step_small

            def step_one(action: np.ndarray, pos_out: np.ndarray, vel_out: np.ndarray,
                         act_out: np.ndarray, obs_out: np.ndarray, reward_out: np.ndarray,
                         hits_out: np.ndarray) -> None:
                force(rows[0], action, dist, softplus, params, tile, rows[1], pos_out, vel_out,
                      act_out, dist)
                rows.reverse()
                sqrt(dist_t, out=dist_t)
                finish(rows[0], dist, goals, assignment, params, tile, True, obs_out, reward_out,
                       hits_out, softplus)
                c.softplus(kernels, zero, vector if torch.get_num_threads() == 1 else 0)

            return step_one

        def step_chunks(action: np.ndarray, pos_out: np.ndarray, vel_out: np.ndarray,
                        act_out: np.ndarray, obs_out: np.ndarray, reward_out: np.ndarray,
                        hits_out: np.ndarray) -> None:
            alone = torch.get_num_threads() == 1
            for c in self._chunks:
                lo, hi = c.lo, c.hi
                dist, softplus = c.pairs_np["dist"], c.pairs_np["softplus"]
                force(c.rows[0], action[lo:hi], dist, softplus, params, tile, c.rows[1],
                      pos_out[lo:hi], vel_out[lo:hi], act_out[lo:hi], dist)
                c.rows.reverse()
                c.sqrt()
                finish(c.rows[0], dist, goals[lo:hi], assignment[lo:hi], params, tile, True,
                       obs_out[lo:hi], reward_out[lo:hi], hits_out[lo:hi], softplus)
                if alone:
                    c.softplus(kernels, zero, vector)
            if not alone:
                self._softplus(per_chunk=False)

        return step_chunks

    def _step_numba(self, action: torch.Tensor) -> StepResult:
        cfg = self.config
        s = self.state
        b, n = self.batch_size, cfg.n_agents
        u = action.to(device=self.device, dtype=self.dtype).contiguous()
        if u.shape != (b, n, 2):
            raise ValueError(f"action has shape {tuple(u.shape)}; expected {(b, n, 2)}")
        self._sync(s.pos, s.vel)
        pos, vel = torch.empty((b, n, 2), dtype=self.dtype), torch.empty((b, n, 2), dtype=self.dtype)
        obs = _empty((b, n, cfg.obs_dim), self.dtype)
        reward = torch.empty((b, n), dtype=self.dtype)
        hits = torch.empty((b, n), dtype=torch.long)
        s.pos, s.vel, s.t = pos, vel, s.t + 1
        step = self._stepper(_words(s.goals.contiguous()), _np(s.assignment.contiguous()))
        step(_np(u), _words(pos), _words(vel), self._action_scratch, _words(obs), reward.numpy(),
             hits.numpy())
        self._mark_synced(pos, vel)
        reward = self._scenario_end_of_step(s, reward)
        return StepResult(obs=obs, goals=s.goals.clone(), reward=reward, collisions=hits,
                          done=s.t >= cfg.horizon)

    def _scenario_end_of_step(self, s: NavState, reward: torch.Tensor) -> torch.Tensor:
        """The scenario's hooks at the end of a step (lga.env.scenarios): its reward bonus, from the
        distance after the move to the landmark acted on, then z^{t+1} and G^{t+1}.
        """
        if self._has_bonus:
            bonus = self.dynamics.reward_bonus(self._goal_distance(s))
            if bonus is not None:
                reward = reward + bonus
        self.dynamics.advance(s)
        return reward

    # --- the torch implementation ---------------------------------------------------------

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
        j, sign * v_p if i is the pair's first agent, -sign * v_p if its second (exact).
        """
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
        pair offsets delta = p_i - p_j [P, 2, B] (the negation is exact).
        """
        if _tracks_grad(pos, vel):
            return observe(pos, vel)
        b, n = pos.shape[:2]
        rel = self._per_agent(delta, -1).permute(3, 0, 1, 2)  # [B, N, N-1, 2]: p_j - p_i
        rel = rel.reshape(b, n, 2 * (n - 1))  # the one copy to the public layout
        words = torch.cat([_xy_words(vel), _xy_words(pos), _xy_words(rel)], dim=2)  # [B, N, N+1]
        return words.view(pos.dtype)  # [B, N, D]

    def _step_torch(self, action: torch.Tensor) -> StepResult:
        cfg = self.config
        s = self.state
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
        goal_distance = self._goal_distance(s)  # [B, N]
        reward = -goal_distance - cfg.collision_penalty * hits.to(self.dtype)
        bonus = self.dynamics.reward_bonus(goal_distance)  # scenario hook: relay's arrivals
        if bonus is not None:
            reward = reward + bonus
        self.dynamics.advance(s)  # scenario hook: z^{t+1}, then G^{t+1} (lga.env.scenarios)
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
        """Distance of each agent to its assigned landmark now  [B, N].

        Returns:
            [B, N] |p_i - G_{z_i}| in world units, for the current state.
        """
        s = self.state
        return torch.linalg.vector_norm(s.pos - assigned_goal(s.goals, s.assignment), dim=-1)

    # --- whole episodes -------------------------------------------------------------------

    @torch.no_grad()
    def rollout_episode(self, policy: Policy, seed: int | None = None,
                        options: dict[str, Any] | None = None, noise: float = 0.0,
                        noise_generator: torch.Generator | None = None) -> Trajectories:
        """Reset, then run the policy following z^t for a whole episode in every slot.

        Per step: a = clip(policy(o, G_z) + noise * eps, -1, 1), eps ~ N(0, I) drawn in float64
        from `noise_generator` (default: the env's generator), then a step. With the numba
        backend each step writes straight into the recorded (time-major) trajectories, one
        kernel call per step; the results equal those of `lga.env.rollout.rollout_stepwise`, which
        calls `step`, bit for bit. Actions are recorded in the environment's dtype. Where the
        goals or the assignment move within the episode (a scenario other than static, or a
        schedule), the episode goes through `step`, recording G^t and z^t at every step.

        Args:
            policy: (obs [B, N, D], assigned goal [B, N, 2] absolute) -> action [B, N, 2].
            seed: passed to `reset`.
            options: passed to `reset`.
            noise: standard deviation of the Gaussian action noise (0: none).
            noise_generator: where the noise is drawn from; None: the env's generator.

        Returns:
            The B episodes, batch first, with the executed (noisy, clipped) actions and the
            hidden z^t (evaluation only).

        Raises:
            ValueError: the policy returns an action of another shape (fused path).
        """
        cfg = self.config
        obs0, goals = self.reset(seed=seed, options=options)
        s = self.state
        b, n, k, h, d = self.batch_size, cfg.n_agents, cfg.n_goals, cfg.horizon, cfg.obs_dim
        dev, dt, shape = self.device, self.dtype, torch.Size((b, n, 2))
        # One buffer for the float records: obs[t] = o^t (seen at step t), act, pos, rew (the
        # (x, y) ones first, so each starts at a whole (x, y) word).
        sizes = [h * b * n * d, h * b * n * 2, (h + 1) * b * n * 2, h * b * n]
        obs, act, pos, rew = _empty((sum(sizes),), dt, dev).split(sizes)
        obs, act = obs.view(h, b, n, d), act.view(h, b, n, 2)
        rew, pos = rew.view(h, b, n), pos.view(h + 1, b, n, 2)
        col = _empty((h, b, n), torch.long, dev)
        obs[0], pos[0] = obs0, s.pos
        goal = self.dynamics.acting_goal(s, assigned_goal(goals, s.assignment))  # [B, N, 2]: fixed if static
        gen = noise_generator if noise_generator is not None else self.generator
        static = type(self.dynamics) is Dynamics and (options or {}).get("schedule") is None
        if not static:  # G^t and z^t as the agents see them at step t
            goals_rec = torch.empty((h, b, k, 2), dtype=dt, device=dev)
            z_rec = torch.empty((h, b, n), dtype=torch.long, device=dev)
        fused = self.backend == "numba" and static
        if fused:  # every numpy view the kernels need, made once
            self._sync(s.pos, s.vel)
            vel = torch.empty((b, n, 2), dtype=dt)  # the AoS velocity, only the last one kept
            obs_w, act_w, pos_w, vel_w = _words(obs), _words(act), _words(pos), _words(vel)
            rew_np, col_np, obs_last = rew.numpy(), col.numpy(), _words(obs[0].clone())
            views = [(pos_w[t + 1], act_w[t], obs_w[t + 1] if t + 1 < h else obs_last, rew_np[t],
                      col_np[t]) for t in range(h)]
            step = self._stepper(_words(s.goals.contiguous()), _np(s.assignment.contiguous()))
        obs_t = obs.unbind(0)
        for t in range(h):
            action = policy(obs_t[t], goal)
            if noise > 0:
                eps = torch.randn(action.shape, generator=gen, dtype=torch.float64)
                action = action + noise * eps.to(device=action.device, dtype=action.dtype)
            if not fused:
                action = torch.clamp(action.to(device=dev, dtype=dt), -1.0, 1.0)
                act[t] = action
                if not static:
                    goals_rec[t], z_rec[t] = s.goals, s.assignment
                out = self.step(action)
                if not static:
                    goal = self.dynamics.acting_goal(s, assigned_goal(s.goals, s.assignment))
                rew[t], col[t], pos[t + 1] = out.reward, out.collisions, s.pos
                if t + 1 < h:
                    obs[t + 1] = out.obs
                continue
            if action.dtype is not dt or not action.is_cpu or not action.is_contiguous():
                action = action.to(device=dev, dtype=dt).contiguous()
            if action.shape != shape:
                raise ValueError(f"the policy's action has shape {tuple(action.shape)}; "
                                 f"expected {shape}")
            pos_w1, act_wt, obs_w1, rew_wt, col_wt = views[t]
            step(action.detach().numpy() if action.requires_grad else action.numpy(), pos_w1,
                 vel_w, act_wt, obs_w1, rew_wt, col_wt)
        if fused:  # the state owns its tensors, not views of the record
            s.pos, s.vel, s.t = pos[h].clone(), vel, h
            self._mark_synced(s.pos, s.vel)

        def batch_first(x: torch.Tensor) -> torch.Tensor:
            return x.transpose(0, 1).contiguous()

        if static:
            goals_bf = goals.unsqueeze(1).expand(b, h, k, 2).contiguous()
            z_bf = s.assignment.unsqueeze(1).expand(b, h, n).contiguous()
        else:
            goals_bf, z_bf = batch_first(goals_rec), batch_first(z_rec)
        return Trajectories(
            observations=batch_first(obs), actions=batch_first(act), goals=goals_bf,
            rewards=batch_first(rew), collisions=batch_first(col), assignments=z_bf,
            positions=batch_first(pos), final_distance=self.goal_distance())
