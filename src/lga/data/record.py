"""Record demonstrations from any PettingZoo `ParallelEnv`: `record(env, policy, goals_fn, episodes)`.

The user says how to read what the env does not hand out as data: the goal set G^t (`goals_fn`),
and, where known, each agent's position in the goals' coordinates (`positions_fn`, for a
relative goal input) and the assignment z^t (`assignments_fn`, kept as the evaluation-only
hidden label). Every reader is called as `fn(env, observations, infos)` at each step and once
more after the last one (goals and positions only), so H + 1 of them are recorded with the
final observation. Episodes of different lengths are padded to the longest, with `lengths`.

A policy maps the agents' observations and infos to their actions, as PettingZoo's parallel
API does: `policy(observations, infos) -> actions` (dicts by agent name). If it has a
`reset(seed)` method it is called after every `env.reset(seed=seed)`, with that episode's seed,
so a scripted controller can draw its own assignment.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from gymnasium import spaces

from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.progress import ProgressBar

Reader = Callable[[Any, dict[str, Any], dict[str, Any]], Any]  # (env, observations, infos) -> array
ObservationFn = Callable[[Any], Any]  # one agent's observation -> an array


class ParallelPolicy(Protocol):
    """What `record` drives: observations and infos by agent -> actions by agent."""

    def __call__(self, observations: dict[str, Any], infos: dict[str, Any]) -> dict[str, Any]: ...


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Independent, reproducible reset seeds of `episodes` episodes (prefix-stable in `episodes`).

    Args:
        seed: the recording's seed.
        episodes: how many.

    Returns:
        32-bit seeds from SeedSequence(seed).spawn(episodes).
    """
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(episodes)]


def action_kind(env: Any, agents: list[str]) -> tuple[int | None, tuple[int, ...]]:
    """(n_actions, ()) for a Discrete action space shared by all agents, (None, shape) for a Box.

    Args:
        env: the ParallelEnv (its action_space(agent)).
        agents: its agent names, at least one.

    Returns:
        (n, ()) for Discrete(n) starting at 0, (None, box shape) for a Box.

    Raises:
        InputError: agents with different spaces, a Discrete space not starting at 0, or a
            space of another kind.
    """
    first = env.action_space(agents[0])
    for a in agents[1:]:
        if env.action_space(a) != first:
            raise InputError(f"action spaces: {a}'s {env.action_space(a)} differs from {agents[0]}'s "
                             f"{first}; lga's decoder is shared by all agents")
    if isinstance(first, spaces.Discrete):
        if int(first.start) != 0:
            raise InputError(f"action space {first}: discrete actions must start at 0")
        return int(first.n), ()
    if isinstance(first, spaces.Box):
        return None, tuple(int(d) for d in first.shape)
    raise InputError(f"action space {first}: lga records Discrete or Box actions")


class _Episode:
    """The arrays of one episode as lists, step by step."""

    def __init__(self) -> None:
        self.obs: list[np.ndarray] = []  # [N, *obs] per step, H + 1
        self.goals: list[np.ndarray] = []  # [K, G], H + 1
        self.pos: list[np.ndarray] = []  # [N, G], H + 1
        self.act: list[np.ndarray] = []  # [N, ...], H
        self.rew: list[np.ndarray] = []  # [N], H
        self.term: list[np.ndarray] = []  # [N], H
        self.trunc: list[np.ndarray] = []  # [N], H
        self.z: list[np.ndarray] = []  # [N], H


def _stack(values: dict[str, Any], agents: list[str], what: str, t: int,
           convert: Callable[[Any], np.ndarray] = np.asarray) -> np.ndarray:
    missing = [a for a in agents if a not in values]
    if missing:
        raise InputError(f"{what} at step {t}: none for {', '.join(missing)}; lga needs every agent "
                         "live for the whole episode")
    return np.stack([convert(values[a]) for a in agents])


def record(env: Any, policy: ParallelPolicy, goals_fn: Reader, episodes: int, *, seed: int = 0,
           positions_fn: Reader | None = None, assignments_fn: Reader | None = None,
           observation_fn: ObservationFn | None = None, max_steps: int | None = None,
           metadata: dict[str, Any] | None = None, progress: bool = False) -> Demonstrations:
    """Roll `policy` out for `episodes` episodes of a PettingZoo ParallelEnv and record them.

    Args:
        env: any PettingZoo `ParallelEnv` whose agents all live for the whole episode, with
            Box observations (or any, with `observation_fn`) and Discrete or Box actions.
        policy: `policy(observations, infos) -> actions`; its `reset(seed)`, if any, is called
            after each reset.
        goals_fn: `goals_fn(env, observations, infos)` -> the goal set G^t, [K, G].
        episodes: M, at least 1.
        seed: episode e is reset with the e-th seed of `episode_seeds(seed, episodes)`.
        positions_fn: optional `(env, observations, infos)` -> [N, G] agent positions in the
            goals' coordinates (the decoder then sees relative goals).
        assignments_fn: optional `(env, observations, infos)` -> z^t [N] goal indices, the
            hidden label (evaluation only; no learner reads it).
        observation_fn: turns one agent's observation into an array (default: as given).
        max_steps: cut episodes after this many steps (the cut ones count as truncated).
        metadata: extra dataset metadata (e.g. `{"source": ...}`).
        progress: show a progress bar.

    Returns:
        Format-2 Demonstrations (discrete actions with `n_actions` from the Discrete space).

    Raises:
        InputError: episodes < 1, an agent that ends before the others or is missing from a
            step's dicts, an episode that ends at its reset, readers whose shapes change, or
            arrays Demonstrations.from_arrays refuses.
    """
    if episodes < 1:
        raise InputError(f"episodes={episodes}: must be at least 1")
    agents = list(env.possible_agents)
    n_actions, act_shape = action_kind(env, agents)
    convert = observation_fn or np.asarray
    recorded: list[_Episode] = []
    for s in ProgressBar(episode_seeds(seed, episodes), desc="recording", unit="ep", disable=not progress):
        recorded.append(_record_episode(env, policy, agents, s, goals_fn, positions_fn, assignments_fn,
                                        convert, n_actions, max_steps))
    return _demonstrations(recorded, n_actions, act_shape, env, seed, metadata)


def _record_episode(env: Any, policy: ParallelPolicy, agents: list[str], seed: int, goals_fn: Reader,
                    positions_fn: Reader | None, assignments_fn: Reader | None,
                    convert: Callable[[Any], np.ndarray], n_actions: int | None,
                    max_steps: int | None) -> _Episode:
    ep = _Episode()
    obs, infos = env.reset(seed=seed)
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset(seed)
    t = 0
    while True:
        ep.obs.append(_stack(obs, agents, "observations", t, convert))
        ep.goals.append(np.asarray(goals_fn(env, obs, infos), dtype=np.float64))
        if positions_fn is not None:
            ep.pos.append(np.asarray(positions_fn(env, obs, infos), dtype=np.float64))
        if not env.agents or (max_steps is not None and t >= max_steps):
            break
        if set(env.agents) != set(agents):
            raise InputError(f"step {t}: live agents {sorted(env.agents)} are not all of {agents}; lga "
                             "needs every agent live for the whole episode")
        if assignments_fn is not None:
            ep.z.append(np.asarray(assignments_fn(env, obs, infos)))
        actions = policy(obs, infos)
        ep.act.append(_stack(actions, agents, "actions", t))
        obs, rewards, terms, truncs, infos = env.step(actions)
        ep.rew.append(_stack(rewards, agents, "rewards", t).astype(np.float64))
        ep.term.append(_stack(terms, agents, "terminations", t).astype(bool))
        ep.trunc.append(_stack(truncs, agents, "truncations", t).astype(bool))
        ended = ep.term[-1] | ep.trunc[-1]
        if ended.any() and not ended.all():
            raise InputError(f"step {t}: agents {[a for a, e in zip(agents, ended, strict=True) if e]} "
                             "ended while others go on; lga needs every agent live for the whole episode")
        t += 1
    if t == 0:
        raise InputError("an episode ended at its reset; nothing to record")
    if not (ep.term[-1] | ep.trunc[-1]).all():  # cut at max_steps
        ep.trunc[-1] = ~ep.term[-1]
    return ep


def _pad(parts: list[list[np.ndarray]], steps: int) -> np.ndarray:
    """Episodes of per-step arrays [len, ...] padded with zeros to `steps`  [M, steps, ...]."""
    first = np.stack(parts[0])
    out = np.zeros((len(parts), steps, *first.shape[1:]), dtype=first.dtype)
    for m, p in enumerate(parts):
        out[m, :len(p)] = np.stack(p)
    return out


def _demonstrations(recorded: list[_Episode], n_actions: int | None, act_shape: tuple[int, ...],
                    env: Any, seed: int, metadata: dict[str, Any] | None) -> Demonstrations:
    lengths = np.array([len(ep.act) for ep in recorded])
    h = int(lengths.max())
    goal_shapes = {g.shape for ep in recorded for g in ep.goals}
    if len(goal_shapes) != 1 or len(next(iter(goal_shapes))) != 2:
        raise InputError(f"goals_fn: returned shapes {sorted(goal_shapes)}; it must return [K, G] with the "
                         "same K and G at every step")
    obs = _pad([ep.obs for ep in recorded], h + 1)
    if obs.dtype != np.uint8:
        obs = obs.astype(np.float32)
    act = _pad([ep.act for ep in recorded], h)
    if n_actions is None:
        act = act.reshape(*act.shape[:3], int(np.prod(act_shape))).astype(np.float32)
    else:
        act = act.astype(np.int64)
    source = {"recorded_with": "lga.data.record", "env": str((getattr(env, "metadata", None) or {}).get(
        "name", type(env).__name__)), "seed": seed}
    meta = {"source": source, **(metadata or {})}
    return Demonstrations.from_arrays(
        obs, act, _pad([ep.goals for ep in recorded], h + 1).astype(np.float32),
        assignments=_pad([ep.z for ep in recorded], h) if recorded[0].z else None,
        rewards=_pad([ep.rew for ep in recorded], h).astype(np.float32),
        positions=_pad([ep.pos for ep in recorded], h + 1).astype(np.float32) if recorded[0].pos else None,
        terminations=_pad([ep.term for ep in recorded], h),
        truncations=_pad([ep.trunc for ep in recorded], h),
        lengths=lengths if (lengths != h).any() else None, n_actions=n_actions, metadata=meta)
