"""lga.data.record: demonstrations from any PettingZoo ParallelEnv."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from lga.config import EnvConfig
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.data.record import episode_seeds, record
from lga.data.spread import SpreadController, agent_positions, landmarks, make_env
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.pettingzoo import ExpertPolicy, NavParallelEnv, nav_assignment, nav_goals, nav_positions
from lga.env.rollout import rollout_stepwise
from lga.errors import InputError


def test_recording_the_builtin_env_equals_the_batched_rollout():
    cfg = EnvConfig(horizon=12)
    env = NavParallelEnv(cfg)
    demos = record(env, ExpertPolicy(env, PDExpert()), nav_goals, 3, seed=5, positions_fn=nav_positions,
                   assignments_fn=nav_assignment)
    assert demos.version == 2 and demos.observations.shape == (3, 13, 3, 8) and demos.lengths is None
    for m, s in enumerate(episode_seeds(5, 3)):
        core = NavEnv(cfg, batch_size=1)
        ref = rollout_stepwise(core, PDExpert(), seed=s)
        np.testing.assert_array_equal(demos.observations[m, :12], ref.observations[0].numpy())
        np.testing.assert_array_equal(demos.actions[m], ref.actions[0].numpy())
        np.testing.assert_array_equal(demos.step_goals()[m], ref.goals[0].numpy())
        np.testing.assert_array_equal(demos.positions[m], ref.positions[0].numpy())
        np.testing.assert_allclose(demos.rewards[m], ref.rewards[0].numpy(), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(demos.hidden_assignments[m], ref.assignments[0].numpy())
    assert demos.truncations[:, -1].all() and not demos.terminations.any()


def test_the_expert_policy_acts_the_same_with_the_goal_in_the_observation():
    cfg = EnvConfig(horizon=6)
    runs = []
    for goal_in_obs in (False, True):
        env = NavParallelEnv(cfg, goal_in_obs=goal_in_obs)
        runs.append(record(env, ExpertPolicy(env, PDExpert()), nav_goals, 2, seed=3))
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    assert runs[1].observations.shape[-1] == runs[0].observations.shape[-1] + 2


def spread(episodes: int, seed: int = 0, noise: float = 0.1) -> Demonstrations:
    env = make_env()
    ctl = SpreadController(env, noise=noise)
    return record(env, ctl, landmarks, episodes, seed=seed, positions_fn=agent_positions,
                  assignments_fn=ctl.assignments)


def test_recording_mpe2_spread_with_discrete_actions():
    demos = spread(12)
    assert demos.discrete and demos.n_actions == 5 and demos.actions.shape == (12, 25, 3)
    assert demos.observations.shape == (12, 26, 3, 18) and demos.goals.shape == (12, 26, 3, 2)
    z = demos.hidden_assignments
    assert (np.sort(z, -1) == np.arange(3)).all() and (z == z[:, :1]).all()  # injective, per episode
    # the controller reaches its own landmark without noise
    quiet = spread(20, noise=0.0)
    own = np.take_along_axis(quiet.goals[:, -1], quiet.hidden_assignments[:, -1, :, None].repeat(2, -1), 1)
    assert np.linalg.norm(quiet.positions[:, -1] - own, axis=-1).mean() < 0.15
    # deterministic in the seed, and prefix-stable
    assert checksum(spread(4).arrays()) == checksum(demos.subset(4).arrays())
    assert checksum(spread(4, seed=1).arrays()) != checksum(demos.subset(4).arrays())


class Line(ParallelEnv):
    """Two agents on a line with 1-D goals; an episode terminates when both are within 0.2 of
    their goals (so lengths differ), or is truncated after 8 steps."""

    metadata = {"name": "line_v0"}

    def __init__(self, early_agent: bool = False) -> None:
        self.possible_agents = ["a", "b"]
        self.early_agent = early_agent
        self.observation_spaces = {a: spaces.Box(-9, 9, (2,)) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1, 1, (1,)) for a in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _obs(self) -> dict[str, np.ndarray]:
        return {a: np.array([self.x[i], self.t], np.float32) for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: Any = None):
        rng = np.random.default_rng(seed)
        self.x, self.goal, self.t = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2), 0
        self.agents = list(self.possible_agents)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self.x = self.x + np.array([float(actions[a][0]) for a in self.possible_agents])
        self.t += 1
        done = bool((np.abs(self.x - self.goal) < 0.2).all())
        cut = self.t >= 8
        term = {a: done for a in self.agents}
        trunc = {a: cut and not done for a in self.agents}
        if self.early_agent and self.t == 2:
            term["a"] = True
        rew = {a: -abs(self.x[i] - self.goal[i]) for i, a in enumerate(self.possible_agents)}
        obs = self._obs()
        if done or cut:
            self.agents = []
        return obs, rew, term, trunc, {a: {} for a in self.possible_agents}


def line_policy(env: Line):
    def act(obs, infos):
        return {a: np.clip([env.goal[i] - obs[a][0]], -0.5, 0.5) for i, a in enumerate(env.possible_agents)}
    return act


def test_episodes_of_different_lengths_are_padded_with_lengths():
    env = Line()
    goals = lambda e, o, i: np.stack([[g] for g in e.goal] + [[9.0]])  # noqa: E731 - [K=3, G=1]
    demos = record(env, line_policy(env), goals, 6, seed=3)
    assert demos.goal_dim == 1 and demos.lengths is not None and len(set(demos.lengths)) > 1
    h = demos.horizon
    for m, n in enumerate(demos.lengths):
        assert demos.terminations[m, n - 1].all() or demos.truncations[m, n - 1].all()
        assert not demos.terminations[m, n:].any() and not demos.truncations[m, n:].any()
        assert (demos.observations[m, n + 1:] == 0).all() and n <= h
    assert demos.step_positions() is None  # no positions_fn: absolute goals
    cut = record(env, line_policy(env), goals, 6, seed=3, max_steps=2)
    last = np.arange(6), (cut.lengths if cut.lengths is not None else np.full(6, 2)) - 1
    assert cut.horizon == 2 and (cut.terminations[last] ^ cut.truncations[last]).all()
    assert cut.truncations[last].any()  # cut at max_steps: truncated


def test_an_agent_ending_alone_is_refused():
    env = Line(early_agent=True)
    with pytest.raises(InputError, match="ended while others go on"):
        record(env, line_policy(env), lambda e, o, i: np.stack([[g] for g in e.goal]), 2, seed=0)


def test_bad_readers_and_spaces_are_refused():
    env = Line()
    with pytest.raises(InputError, match="goals_fn: returned shapes"):
        record(env, line_policy(env), lambda e, o, i: e.goal, 2)
    env.action_spaces["b"] = spaces.Box(-1, 1, (2,))
    with pytest.raises(InputError, match="differs from a's"):
        record(env, line_policy(env), lambda e, o, i: np.stack([[g] for g in e.goal]), 2)
    with pytest.raises(InputError, match="at least 1"):
        record(Line(), line_policy(env), lambda e, o, i: e.goal, 0)


def test_torch_is_not_needed_by_readers():
    # the built-in readers return numpy copies, never views of the simulator's tensors
    env = NavParallelEnv()
    env.reset(seed=0)
    g = nav_goals(env, {}, {})
    g[:] = 99
    assert not torch.equal(env.core.state.goals[0], torch.full_like(env.core.state.goals[0], 99))


def test_cli_record(tmp_path, capsys):
    from lga.cli.main import main

    out = tmp_path / "spread.npz"
    assert main(["record", "--env", "simple_spread_v3", "--episodes", "3", "--out", str(out), "--quiet"]) == 0
    demos = Demonstrations.load(out)
    assert demos.discrete and demos.metadata["controller"]["name"] == "SpreadController"
    assert main(["record", "--env", "lga", "--episodes", "2", "--horizon", "6", "--out", str(out),
                 "--quiet", "--force"]) == 0
    demos = Demonstrations.load(out)
    assert demos.metadata["env"]["horizon"] == 6 and demos.hidden_assignments is not None
    capsys.readouterr()
    assert main(["record", "--env", "simple_spread_v3", "--noise", "2", "--out", str(out), "--force"]) == 2
    assert "--noise 2.0" in capsys.readouterr().err
