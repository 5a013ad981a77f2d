"""The batched environment: determinism, scripted scenes, observation, reward, shapes (the two
backends against each other: test_env_backends.py; against mpe2: test_env_mpe2.py)."""

from __future__ import annotations

import pytest
import torch

from lga.config import EnvConfig
from lga.env.navenv import NavEnv
from lga.env.physics import assigned_goal, observe
from lga.env.policy_inputs import all_goal_inputs, policy_input


def test_same_seed_same_scene_and_different_seed_differs():
    a, b = NavEnv(batch_size=64), NavEnv(batch_size=64)
    obs_a, goals_a = a.reset(seed=7)
    obs_b, goals_b = b.reset(seed=7)
    assert torch.equal(obs_a, obs_b) and torch.equal(goals_a, goals_b)
    assert torch.equal(a.state.assignment, b.state.assignment)
    obs_c, _ = b.reset(seed=8)
    assert not torch.equal(obs_a, obs_c)


def test_assignment_is_injective_and_uniform():
    env = NavEnv(EnvConfig(n_agents=3, n_goals=4), batch_size=24000)
    env.reset(seed=0)
    z = env.state.assignment
    assert z.shape == (24000, 3)
    assert (torch.sort(z, 1).values.diff(dim=1) != 0).all()
    counts = torch.bincount(z[:, 0], minlength=4).float() / 24000
    assert torch.allclose(counts, torch.full((4,), 0.25), atol=0.02)


def test_fewer_goals_than_agents_share_them_evenly():
    env = NavEnv(EnvConfig(n_agents=5, n_goals=2), batch_size=4000)
    env.reset(seed=0)
    counts = torch.nn.functional.one_hot(env.state.assignment, 2).sum(1)  # [B, K]
    assert set(counts.sort(1).values.unique(dim=0).flatten().tolist()) == {2, 3}  # balanced: 2 + 3
    share = float((env.state.assignment[:, 0] == 0).double().mean())
    assert abs(share - 0.5) < 0.03  # and uniformly random


def test_options_fix_the_scene():
    env = NavEnv(batch_size=2)
    pos = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])
    lm = torch.tensor([[0.9, 0.9], [-0.9, 0.9], [0.0, -0.9]])
    obs, goals = env.reset(seed=3, options={"agent_pos": pos, "landmark_pos": lm, "assignment": [2, 0, 1]})
    assert torch.equal(env.state.pos[1], pos) and torch.equal(goals[0], lm)
    assert env.state.assignment.tolist() == [[2, 0, 1], [2, 0, 1]]
    # o_1 = (vel, pos, p_0 - p_1, p_2 - p_1)
    assert torch.allclose(obs[0, 1], torch.tensor([0, 0, 0.5, 0, -0.5, 0, -0.5, 0.5]))
    env.reset(options={"assignment": [0, 0, 1]})  # agents may share a goal ...
    assert env.state.assignment.tolist() == [[0, 0, 1], [0, 0, 1]]
    with pytest.raises(ValueError, match=r"goal index in \[0, 3\)"):  # ... that exists
        env.reset(options={"assignment": [0, 3, 1]})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"agents": pos})


def test_reward_is_minus_distance_minus_collisions():
    env = NavEnv(batch_size=1, dtype=torch.float64)
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.0], [0.0, 0.9]], dtype=torch.float64)
    lm = torch.tensor([[1.0, 0.0], [0.0, -1.0], [0.0, 0.9]], dtype=torch.float64)
    env.reset(options={"agent_pos": pos, "landmark_pos": lm, "assignment": [0, 1, 2]})
    out = env.step(torch.zeros(1, 3, 2, dtype=torch.float64))
    p = env.state.pos[0]
    assert out.collisions[0].tolist() == [1, 1, 0]
    expected = -torch.linalg.vector_norm(p - lm, dim=-1) - torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    assert torch.allclose(out.reward[0], expected)


def test_policy_input_uses_goal_relative_to_agent():
    pos = torch.rand(5, 3, 2)
    obs = observe(pos, torch.zeros_like(pos))
    goals = torch.rand(5, 4, 2)
    x = all_goal_inputs(obs, goals)
    assert x.shape == (5, 3, 4, obs.shape[-1] + 2)
    assert torch.allclose(x[2, 1, 3, -2:], goals[2, 3] - pos[2, 1])
    z = torch.tensor([[3, 0, 1]] * 5)
    assert torch.allclose(policy_input(obs, assigned_goal(goals, z))[:, 0], x[:, 0, 3])


def test_episode_ends_after_horizon():
    env = NavEnv(batch_size=3)
    env.reset(seed=0)
    for t in range(25):
        out = env.step(torch.zeros(3, 3, 2))
        assert out.done == (t == 24)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(3, 3, 2))


def test_large_batch_steps():
    env = NavEnv(batch_size=100_000)
    env.reset(seed=0)
    out = env.step(torch.rand(100_000, 3, 2) * 2 - 1)
    assert out.obs.shape == (100_000, 3, 8) and torch.isfinite(out.obs).all()


def test_scaled_config_keeps_the_papers_density_and_crossing_time():
    from lga.env.arenas import scaled_env_config

    assert scaled_env_config(3) == EnvConfig() and scaled_env_config(2).arena == 1.0
    cfg = scaled_env_config(12, n_goals=14, collision_penalty=0.5)
    assert cfg.arena == pytest.approx(2.0) and cfg.horizon == 50  # sqrt(12 / 3) = 2
    assert (cfg.n_agents, cfg.n_goals, cfg.collision_penalty) == (12, 14, 0.5)
    # agents per unit area as in the paper's arena
    assert cfg.n_agents / (2 * cfg.arena) ** 2 == pytest.approx(3 / 4)
    env = NavEnv(cfg, batch_size=500)
    obs, goals = env.reset(seed=0)
    assert goals.abs().max() <= cfg.arena and goals.abs().max() > 0.9 * cfg.arena


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_an_action_of_the_wrong_shape_is_refused_by_both_backends(backend: str):
    env = NavEnv(batch_size=4, backend=backend)
    env.reset(seed=0)
    for bad in (torch.zeros(3, 2), torch.zeros(1, 3, 2), torch.zeros(4, 3, 5)):
        with pytest.raises(ValueError, match=r"action has shape .*expected \(4, 3, 2\)"):
            env.step(bad)
    env.step(torch.zeros(4, 3, 2))
    with pytest.raises(ValueError, match=r"policy's action has shape \(3, 2\)"):
        env.rollout_episode(lambda obs, goal: torch.zeros(3, 2))
