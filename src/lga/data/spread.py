"""The documented mpe2 example: `simple_spread_v3` with its default discrete actions.

mpe2's agents cover landmarks with no assignment of their own; `SpreadController` gives each
episode one (a uniformly random injective map agents -> landmarks, drawn from the episode's
seed) and drives agent i to landmark z_i with the discrete action closest to a braking
controller's wish, so a dataset recorded through `lga.data.record` is goal-conditioned with a hidden
assignment, and lga must recover it. mpe2 is an optional dependency (the `test` extra): it is
imported only when an env is made.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lga.errors import InputError

# mpe2's discrete actions: no-op, left, right, down, up, as unit force directions.
SPREAD_ACTIONS = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
ENV_NAME = "simple_spread_v3"


def make_env(n_agents: int = 3, horizon: int = 25, **kwargs: Any) -> Any:
    """mpe2's simple_spread_v3 parallel env with discrete actions (N agents, N landmarks).

    Args:
        n_agents: N (mpe2's N).
        horizon: steps per episode (mpe2's max_cycles).
        **kwargs: other simple_spread_v3.parallel_env arguments (e.g. render_mode).

    Returns:
        The mpe2 ParallelEnv.

    Raises:
        InputError: mpe2 is not installed.
    """
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        raise InputError("--env simple_spread_v3 needs mpe2: pip install 'mpe2==1.1.1'") from None
    return simple_spread_v3.parallel_env(N=n_agents, max_cycles=horizon, continuous_actions=False,
                                         **kwargs)


def landmarks(env: Any, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """The goal set G^t: every landmark's position  [K, 2].

    Args:
        env: an mpe2 spread env (read through env.unwrapped.world).
        observations: not read.
        infos: not read.

    Returns:
        [K, 2] float64 landmark positions.
    """
    return np.stack([lm.state.p_pos for lm in env.unwrapped.world.landmarks])


def agent_positions(env: Any, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """Each agent's position, in the landmarks' coordinates  [N, 2].

    Args:
        env: an mpe2 spread env (read through env.unwrapped.world).
        observations: not read.
        infos: not read.

    Returns:
        [N, 2] float64 agent positions.
    """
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
