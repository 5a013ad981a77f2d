"""PettingZoo conventions: env() / parallel_env() / raw_env, the registry, goal_in_obs."""

from __future__ import annotations

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test

from lga import nav_v0
from lga.env.physics import assigned_goal


@pytest.mark.parametrize("goal_in_obs", [False, True])
def test_pettingzoo_api_tests_pass(goal_in_obs: bool):
    parallel_api_test(nav_v0.parallel_env(goal_in_obs=goal_in_obs), num_cycles=200)
    api_test(nav_v0.env(goal_in_obs=goal_in_obs), num_cycles=50)


def test_the_registry_makes_both_forms():
    par = pettingzoo.make("parallel", "lga/Nav-v0", goal_in_obs=True, max_cycles=7, n_agents=4, n_goals=5)
    assert par.config.horizon == 7 and par.possible_agents == [f"agent_{i}" for i in range(4)]
    assert par.observation_space("agent_0").shape == (4 + 2 * 3 + 2,)
    aec = pettingzoo.make("aec", "lga/Nav-v0")
    aec.reset(seed=0)
    assert aec.agent_selection == "agent_0"
    assert isinstance(nav_v0.raw_env(), pettingzoo.AECEnv)


def test_goal_in_obs_appends_the_own_goal_relative_to_the_agent():
    plain, with_goal = nav_v0.parallel_env(), nav_v0.parallel_env(goal_in_obs=True)
    a, _ = plain.reset(seed=3)
    b, infos = with_goal.reset(seed=3)
    for _ in range(2):
        s = with_goal.core.state
        own = (assigned_goal(s.goals, s.assignment) - s.pos)[0].numpy()  # [N, 2]
        for i, agent in enumerate(with_goal.possible_agents):
            np.testing.assert_array_equal(b[agent][:-2], a[agent])
            np.testing.assert_allclose(b[agent][-2:], own[i], rtol=0, atol=1e-6)
            np.testing.assert_allclose(b[agent][-2:], infos[agent]["goal"] - b[agent][2:4], atol=1e-6)
            assert with_goal.observation_space(agent).contains(b[agent])
        actions = {agent: np.full(2, 0.3, np.float32) for agent in plain.possible_agents}
        a, *_ = plain.step(actions)
        b, _, _, _, infos = with_goal.step(actions)
