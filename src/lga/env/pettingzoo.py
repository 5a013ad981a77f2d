"""PettingZoo `ParallelEnv` adapter over the batched `NavEnv` (one episode, batch_size=1).

It lets standard multi-agent tooling (PettingZoo tests, wrappers, MARL libraries) drive the
same physics and rewards as the batched core, step for step.

What each agent receives:

- observation: the paper observation o_i = (own velocity, own position, other agents'
  positions relative to i), `Box(-inf, inf, (obs_dim,))`. It never contains the assignment.
- ``infos[agent]["goals"]``: the goal set G^t, all landmark positions ``[K, 2]``, at the step
  the infos belong to (landmarks move in the ``moving`` scenario, see lga.env.scenarios).
- ``infos[agent]["goal"]``: the position ``[2]`` of the agent's own landmark at that step (it
  changes when the scenario or a ``schedule`` re-tasks the agent). This is
  the re-tasking input a deployed goal-conditioned policy pi(a | o, g) must be given (the
  operator tells the agent where to go); it is NOT a training label, and the assignment index
  z_i itself is never exposed.
- ``infos[agent]["collisions"]``: number of other agents in contact with the agent.
- with ``goal_in_obs=True``, the observation also ends with the agent's own goal relative to
  it, g_i - p_i (the space is 2 wider), so standard MARL trainers, which never look in infos,
  can train goal-conditioned policies.

`lga.nav_v0` gives it PettingZoo's module conventions (`env()`, `parallel_env()`, `raw_env`)
and registers it as ``lga/Nav-v0``.

Actions are the native force command u in [-1, 1]^2 (`Box(-1, 1, (2,))`). Episodes end by
truncation after ``config.horizon`` steps (all agents at once); there is no termination.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from PIL import Image, ImageDraw

from lga.config import EnvConfig
from lga.env.navenv import NavEnv, StepResult
from lga.env.physics import assigned_goal
from lga.env.scenarios import SCENARIO_OPTIONS

RESET_OPTIONS = ("agent_pos", "landmark_pos", "assignment", *SCENARIO_OPTIONS)
VIEW_HALF_EXTENT = 1.5  # the rendered arena is at least [-1.5, 1.5]^2
VIEW_PAD = 0.1  # world units kept free around the outermost entity when the view grows
LANDMARK_RADIUS = 0.05  # world units; agents are drawn with config.agent_radius (0.15)
BACKGROUND = (255, 255, 255)
ARENA_EDGE = (200, 200, 200)
LANDMARK_OUTLINE = (0, 0, 0)
# Well-separated colours for the first landmarks; further ones come from the golden-ratio hue walk.
PALETTE = [
    (230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (128, 128, 0), (0, 128, 128), (170, 110, 40),
]


def landmark_color(index: int) -> tuple[int, int, int]:
    """A distinct RGB colour per landmark index (agents take their landmark's colour).

    Args:
        index: the landmark index k >= 0.

    Returns:
        (r, g, b) in 0..255: PALETTE's for the first 10, then a golden-ratio hue walk.
    """
    if index < len(PALETTE):
        return PALETTE[index]
    hue = (index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 0.85)
    return int(r * 255), int(g * 255), int(b * 255)


class NavParallelEnv(ParallelEnv[str, np.ndarray, np.ndarray]):
    """N agents navigating to K landmarks as a PettingZoo parallel environment.

    `dtype` is the simulation precision of the core `NavEnv`; observation and action spaces
    (and the returned arrays) use the matching numpy dtype, float32 by default.
    """

    metadata: dict[str, Any] = {
        "name": "lga_nav_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None,
                 dtype: torch.dtype = torch.float32, render_size: int = 400,
                 goal_in_obs: bool = False) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: supported modes are "
                             f"{self.metadata['render_modes']} or None")
        self.config = config or EnvConfig()
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.goal_in_obs = bool(goal_in_obs)
        self.core = NavEnv(self.config, batch_size=1, device="cpu", dtype=dtype)
        self.np_dtype = torch.empty((), dtype=dtype).numpy().dtype
        cfg = self.config
        self.possible_agents = [f"agent_{i}" for i in range(cfg.n_agents)]
        self.agents: list[str] = []
        # Built once so that observation_space(a) is observation_space(a) (seeding works).
        self.observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (cfg.obs_dim + (2 if self.goal_in_obs else 0),),
                          dtype=self.np_dtype)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (2,), dtype=self.np_dtype) for a in self.possible_agents
        }
        # Global state for centralised critics: positions, velocities, landmarks (no assignment).
        self.state_space = spaces.Box(-np.inf, np.inf, (4 * cfg.n_agents + 2 * cfg.n_goals,),
                                      dtype=self.np_dtype)

    def observation_space(self, agent: str) -> spaces.Box:
        """The cached observation space of `agent`.

        Args:
            agent: a name of possible_agents ("agent_0"); another is a KeyError.

        Returns:
            Box(-inf, inf, (obs_dim,)), 2 wider with goal_in_obs; the same object every call.
        """
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The cached action space of `agent`.

        Args:
            agent: a name of possible_agents; another is a KeyError.

        Returns:
            Box(-1, 1, (2,)); the same object every call.
        """
        return self.action_spaces[agent]

    def _numpy(self, t: torch.Tensor) -> np.ndarray:
        """A detached numpy copy in the spaces' dtype (no aliasing of the core's tensors)."""
        return t.detach().cpu().numpy().astype(self.np_dtype, copy=True)

    def _infos(self, goals: torch.Tensor, collisions: torch.Tensor) -> dict[str, dict]:
        """Per-agent infos: goal set G^t, the agent's own goal and its collision count."""
        s = self.core.state
        goal_set = self._numpy(goals[0])
        own = self._numpy(assigned_goal(s.goals, s.assignment)[0])
        infos: dict[str, dict] = {}
        for i, a in enumerate(self.possible_agents):
            infos[a] = {"goals": goal_set.copy(), "goal": own[i].copy(),
                        "collisions": int(collisions[0, i])}
        return infos

    def _observations(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        """Split the core's [1, N, D] observation into one array per agent (with goal_in_obs,
        each agent's own goal relative to it appended: [D + 2]).
        """
        if self.goal_in_obs:
            s = self.core.state
            own = assigned_goal(s.goals, s.assignment) - s.pos  # [1, N, 2]
            obs = torch.cat([obs, own.to(obs.dtype)], dim=-1)
        arr = self._numpy(obs[0])
        return {a: arr[i].copy() for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode. Without a seed the core generator continues (a new scene).

        Only NavEnv's options are forwarded ("agent_pos", "landmark_pos", "assignment" and the
        scenario's "schedule", "landmark_vel"); other keys are ignored, as PettingZoo's API test
        passes arbitrary options.

        Args:
            seed: reset seed of the core env; None goes on with its generator.
            options: reset options, as above.

        Returns:
            (observations {agent: [obs_dim] array}, infos {agent: {"goals", "goal",
            "collisions"}}).

        Raises:
            ValueError: the core env refuses an option.
        """
        known = {k: v for k, v in (options or {}).items() if k in RESET_OPTIONS}
        obs, goals = self.core.reset(seed=seed, options=known)
        self.agents = self.possible_agents[:]
        s = self.core.state
        collisions = self.core.collisions(s.pos)
        return self._observations(obs), self._infos(goals, collisions)

    def step(self, actions: dict[str, Any]) -> tuple[
            dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool],
            dict[str, dict]]:
        """Apply every live agent's force command; all agents are truncated at the horizon.

        Args:
            actions: {agent: [2] force command} for every live agent (clipped to [-1, 1]).

        Returns:
            (observations, rewards {agent: float}, terminations (all False), truncations (all
            True at the horizon), infos), each keyed by agent.

        Raises:
            RuntimeError: no live agents (before reset, or after the last step).
            KeyError: a live agent without an action.
        """
        if not self.agents:
            raise RuntimeError("no live agents: the episode is over (or not started); call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"no action for agent(s) {missing}; every live agent must act")
        u = np.stack([np.asarray(actions[a], dtype=np.float64).reshape(2)
                      for a in self.possible_agents])
        result: StepResult = self.core.step(torch.as_tensor(u[None], dtype=self.core.dtype))
        obs = self._observations(result.obs)
        rewards = {a: float(result.reward[0, i]) for i, a in enumerate(self.possible_agents)}
        terminations = dict.fromkeys(self.possible_agents, False)
        truncations = dict.fromkeys(self.possible_agents, bool(result.done))
        infos = self._infos(result.goals, result.collisions)
        if result.done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state (all positions, velocities, landmark positions); no assignment.

        Returns:
            [4 N + 2 K] in the spaces' dtype: positions [N, 2], velocities [N, 2], landmarks
            [K, 2], each flattened.
        """
        s = self.core.state
        return np.concatenate([self._numpy(s.pos[0]).ravel(), self._numpy(s.vel[0]).ravel(),
                               self._numpy(s.goals[0]).ravel()])

    def render(self) -> np.ndarray | None:
        """An H x W x 3 uint8 frame: landmarks as small outlined discs, agents as discs of
        radius agent_radius in their assigned landmark's colour. The view is [-1.5, 1.5]^2,
        enlarged to contain every entity.

        Returns:
            [render_size, render_size, 3] uint8, or None (with a warning) without a render mode.
        """
        if self.render_mode is None:
            gymnasium.logger.warn(
                "You are calling render method without specifying any render mode."
            )
            return None
        s = self.core.state
        pos = s.pos[0].detach().cpu().double().numpy()
        goals = s.goals[0].detach().cpu().double().numpy()
        assignment = s.assignment[0].cpu().numpy()
        r_agent = self.config.agent_radius
        extent = max(VIEW_HALF_EXTENT, float(np.abs(pos).max()) + r_agent + VIEW_PAD,
                     float(np.abs(goals).max()) + LANDMARK_RADIUS + VIEW_PAD)
        size = self.render_size
        scale = size / (2 * extent)  # pixels per world unit

        def to_px(x: float, y: float) -> tuple[float, float]:
            return (x + extent) * scale, (extent - y) * scale  # image rows grow downward

        img = Image.new("RGB", (size, size), BACKGROUND)
        draw = ImageDraw.Draw(img)
        a = self.config.arena
        x0, y0 = to_px(-a, a)
        x1, y1 = to_px(a, -a)
        draw.rectangle([x0, y0, x1, y1], outline=ARENA_EDGE)
        for i, (x, y) in enumerate(pos):
            cx, cy = to_px(float(x), float(y))
            rr = r_agent * scale
            draw.ellipse([cx - rr, cy - rr, cx + rr, cy + rr],
                         fill=landmark_color(int(assignment[i])))
        # Landmarks on top, outlined, so one under its agent stays visible.
        for k, (x, y) in enumerate(goals):
            cx, cy = to_px(float(x), float(y))
            rr = LANDMARK_RADIUS * scale
            draw.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], fill=landmark_color(k),
                         outline=LANDMARK_OUTLINE)
        return np.asarray(img, dtype=np.uint8)

    def close(self) -> None:
        """Nothing to release: rendering is offscreen."""


# ------------------------------------------------------------------ recording (lga.data.record)


def nav_goals(env: NavParallelEnv, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """The goal set G^t of the env now  [K, 2] (a `goals_fn` for `lga.data.record`)."""
    return env._numpy(env.core.state.goals[0])


def nav_positions(env: NavParallelEnv, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """Every agent's position now  [N, 2] (a `positions_fn` for `lga.data.record`)."""
    return env._numpy(env.core.state.pos[0])


def nav_assignment(env: NavParallelEnv, observations: dict[str, Any], infos: dict[str, Any]) -> np.ndarray:
    """z^t, read from the simulator by the recorder that runs it (the hidden label)."""
    return env.core.state.assignment[0].cpu().numpy().copy()


class ExpertPolicy:
    """The PD expert in PettingZoo's parallel signature: each agent heads for its own landmark,
    `infos[agent]["goal"]`, with Gaussian action noise drawn from the episode's seed.
    """

    def __init__(self, env: NavParallelEnv, expert: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                 noise: float = 0.0) -> None:
        self.env, self.expert, self.noise = env, expert, noise
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        """Restart the action noise for an episode.

        Args:
            seed: the episode's seed; the noise stream is numpy's default_rng(seed).
        """
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict[str, Any], infos: dict[str, Any]) -> dict[str, np.ndarray]:
        agents = self.env.possible_agents
        dtype = self.env.core.dtype
        width = self.env.core.config.obs_dim  # with goal_in_obs, the appended goal is not the expert's
        obs = torch.as_tensor(np.stack([observations[a][:width] for a in agents])[None], dtype=dtype)
        goal = torch.as_tensor(np.stack([infos[a]["goal"] for a in agents])[None], dtype=dtype)
        u = self.expert(obs, goal)[0].double().numpy()
        if self.noise > 0:
            u = u + self.noise * self.rng.standard_normal(u.shape)
        u = np.clip(u, -1.0, 1.0).astype(self.env.np_dtype)
        return {a: u[i] for i, a in enumerate(agents)}
