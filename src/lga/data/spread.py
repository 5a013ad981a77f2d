"""The documented mpe2 example: `simple_spread` (v3 of mpe2 1.1.1, v4 of mpe2 1.2.0) with its
default discrete actions.

mpe2's agents cover landmarks with no assignment of their own; `SpreadController` gives each
episode one (a uniformly random injective map agents -> landmarks, drawn from the episode's
seed) and drives agent i to landmark z_i with the discrete action closest to a braking
controller's wish, so a dataset recorded through `lga.data.record` is goal-conditioned with a hidden
assignment, and lga must recover it. mpe2 is an optional dependency (the `mpe2` extra): it is
imported only when an env is made.

Versions: mpe2 1.2.0 ships `simple_spread_v4` only. At its defaults (full observability, no
ending on success) v4 is v3 step for step: the same physics, observations, rewards and
truncation at `max_cycles` (tests/test_env_mpe2.py checks it against mpe2 1.1.1). So
`make_env("v3")` uses mpe2's own v3 where mpe2 1.1.1 is installed and v4 at those settings on
mpe2 >= 1.2; `make_env("v4")` needs mpe2 >= 1.2 and takes v4's partial observability
(`radius`, `num_agent_neighbors`, `num_landmark_neighbors`, `knn_mode`: unobserved entities are
zeros in a fixed-size observation, so the dataset keeps one shape) and `terminate_on_success`
(an episode that succeeds ends early, on its last cycle too, by termination).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from lga.errors import InputError

# mpe2's discrete actions: no-op, left, right, down, up, as unit force directions.
SPREAD_ACTIONS = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
Version = Literal["v3", "v4"]
VERSIONS: tuple[Version, ...] = ("v3", "v4")
V4_OPTIONS = ("radius", "num_agent_neighbors", "num_landmark_neighbors", "knn_mode", "terminate_on_success")
MPE2_FIX = "install it: pip install 'lga[mpe2]'"


def mpe2_version() -> str:
    """The installed mpe2's version, or "" without mpe2."""
    try:
        import mpe2
    except ImportError:
        return ""
    return str(getattr(mpe2, "__version__", "unknown"))


def make_env(n_agents: int = 3, horizon: int = 25, version: Version = "v3", **kwargs: Any) -> Any:
    """mpe2's simple_spread parallel env with discrete actions (N agents, N landmarks).

    Args:
        n_agents: N (mpe2's N).
        horizon: steps per episode (mpe2's max_cycles).
        version: "v3" (mpe2 1.1.1's, or v4 at v3's settings on mpe2 >= 1.2) or "v4" (mpe2 >= 1.2).
        **kwargs: other parallel_env arguments (render_mode; for v4 also V4_OPTIONS).

    Returns:
        The mpe2 ParallelEnv.

    Raises:
        InputError: mpe2 missing or without the version, or v4's options given for v3.
    """
    if version not in VERSIONS:
        raise InputError(f"version {version!r}: simple_spread comes as {', '.join(VERSIONS)}")
    given = sorted(k for k in kwargs if k in V4_OPTIONS)
    if version == "v3" and given:
        raise InputError(f"{', '.join(given)}: options of simple_spread_v4 (mpe2 1.2.0); v3 observes "
                         "everything and ends at max_cycles")
    if not mpe2_version():
        raise InputError(f"--env simple_spread_{version} needs mpe2; {MPE2_FIX}")
    try:
        from mpe2 import simple_spread_v4
    except ImportError:
        simple_spread_v4 = None
    if version == "v4":
        if simple_spread_v4 is None:
            raise InputError(f"--env simple_spread_v4 needs mpe2 >= 1.2.0 (this is {mpe2_version()}); "
                             "pip install -U 'lga[mpe2]'")
        try:
            return simple_spread_v4.parallel_env(N=n_agents, max_cycles=horizon, continuous_actions=False,
                                                 **kwargs)
        except AssertionError as e:  # mpe2 checks its options with asserts
            raise InputError(f"simple_spread_v4: {e}") from None
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        if simple_spread_v4 is None:
            raise InputError(f"--env simple_spread_v3: mpe2 {mpe2_version()} has no simple_spread; "
                             f"{MPE2_FIX}") from None
        # v4 at its defaults is v3 (module docstring)
        return simple_spread_v4.parallel_env(N=n_agents, max_cycles=horizon, continuous_actions=False,
                                             **kwargs)
    return simple_spread_v3.parallel_env(N=n_agents, max_cycles=horizon, continuous_actions=False, **kwargs)


def assigned_landmarks(env: Any, assignment: dict[str, int] | list[int]) -> Any:
    """A goal reader for lga.policy.Policy in mpe2's spread: agent i's goal is landmark z_i (the
    task the operator gives), read from the env's world, so it works under v4's partial
    observability too.

    Args:
        env: the mpe2 spread env the policy acts in.
        assignment: z, by agent name or in the order of env.possible_agents.

    Returns:
        `(agent, observation, info) -> [2]` the landmark's position.
    """
    z = assignment if isinstance(assignment, dict) else \
        dict(zip(env.possible_agents, assignment, strict=True))

    def goal(agent: str, observation: Any, info: Any) -> np.ndarray:
        return np.asarray(env.unwrapped.world.landmarks[int(z[agent])].state.p_pos)

    return goal


def landmarks(env: Any, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """The goal set G^t: every landmark's position  [K, 2]."""
    return np.stack([lm.state.p_pos for lm in env.unwrapped.world.landmarks])


def agent_positions(env: Any, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """Each agent's position, in the landmarks' coordinates  [N, 2]."""
    return np.stack([ag.state.p_pos for ag in env.unwrapped.world.agents])


class SpreadController:
    """Scripted goal-conditioned controller for simple_spread with discrete actions.

    Agent i heads for the point where it would coast to a stop, p + coast * v, short of its
    landmark: it takes the discrete action whose direction best matches landmark - that point,
    or no-op within `deadband` of it. With probability `noise` an action is uniform instead
    (diverse demonstrations). `assignment` is the episode's map agents -> landmarks.
    """

    def __init__(self, env: Any, noise: float = 0.1, coast: float = 0.4, deadband: float = 0.03) -> None:
        self.env, self.noise, self.coast, self.deadband = env, noise, coast, deadband
        self.agents = list(env.possible_agents)
        self.rng = np.random.default_rng(0)
        self.assignment = np.arange(len(self.agents))

    def reset(self, seed: int) -> None:
        """A new episode: its own assignment and noise stream, both from `seed`.

        Args:
            seed: the episode's reset seed (record passes it after env.reset).
        """
        self.rng = np.random.default_rng(seed)
        k = len(self.env.unwrapped.world.landmarks)
        self.assignment = self.rng.permutation(k)[:len(self.agents)]

    def act(self, vel: np.ndarray, pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Discrete actions [N] for velocities, positions and own goals [N, 2].

        Args:
            vel: [N, 2] agent velocities.
            pos: [N, 2] agent positions.
            goal: [N, 2] each agent's own landmark.

        Returns:
            [N] int indices into SPREAD_ACTIONS (0 = no-op within the deadband), without noise.
        """
        wish = goal - (pos + self.coast * vel)  # [N, 2]
        best = (wish @ SPREAD_ACTIONS[1:].T).argmax(-1) + 1  # [N]
        return np.where(np.abs(wish).max(-1) < self.deadband, 0, best)

    def __call__(self, observations: dict[str, Any], infos: dict[str, Any]) -> dict[str, int]:
        obs = np.stack([observations[a] for a in self.agents]).astype(np.float64)  # [N, 18]
        goal = landmarks(self.env, observations, infos)[self.assignment]  # [N, 2]
        actions = self.act(obs[:, 0:2], obs[:, 2:4], goal)
        random = self.rng.random(len(self.agents)) < self.noise
        uniform = self.rng.integers(0, len(SPREAD_ACTIONS), len(self.agents))
        actions = np.where(random, uniform, actions)
        return {a: int(u) for a, u in zip(self.agents, actions, strict=True)}

    def assignments(self, env: Any, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
        """z^t for `lga.data.record`: the episode's assignment (fixed within it).

        Args:
            env: not read.
            observations: not read.
            infos: not read.

        Returns:
            [N] int64 copy of the assignment (the hidden label).
        """
        return self.assignment.copy()
