"""The scripted expert reaches its landmarks and beats an untrained network by far."""

from __future__ import annotations

import torch

from lga.env.arenas import scaled_env_config
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.rollout import rollout


def test_expert_reaches_assigned_landmarks():
    tr = rollout(NavEnv(batch_size=4000), PDExpert(), seed=0, noise=0.1)
    success = (tr.final_distance < 0.1).float().mean().item()
    assert success > 0.93
    team = tr.rewards.sum(dim=(1, 2)).mean().item()
    assert team > -30


def test_expert_follows_the_assignment_not_the_nearest_landmark():
    env = NavEnv(batch_size=1)
    scene = {"agent_pos": [[0.0, 0.0], [0.6, 0.6], [-0.6, -0.6]],
             "landmark_pos": [[0.8, -0.8], [-0.8, 0.8], [0.0, 0.9]]}
    a = rollout(env, PDExpert(), options={**scene, "assignment": [0, 1, 2]})
    b = rollout(env, PDExpert(), options={**scene, "assignment": [1, 2, 0]})
    assert (a.final_distance < 0.1).all() and (b.final_distance < 0.1).all()
    assert torch.linalg.vector_norm(a.positions[0, -1] - b.positions[0, -1], dim=-1).min() > 0.5


def test_expert_succeeds_with_many_agents_in_the_scaled_arena():
    cfg = scaled_env_config(10)
    tr = rollout(NavEnv(cfg, batch_size=200), PDExpert(), seed=0, noise=0.1)
    assert (tr.final_distance < cfg.success_radius).float().mean().item() > 0.9


def test_expert_reaches_its_landmark_among_spare_ones():
    cfg = scaled_env_config(5, n_goals=8)  # K > N: three landmarks nobody is assigned
    tr = rollout(NavEnv(cfg, batch_size=300), PDExpert(), seed=1, noise=0.1)
    assert tr.observations.shape == (300, cfg.horizon, 5, cfg.obs_dim)
    assert tr.goals.shape == (300, cfg.horizon, 8, 2)
    assert (tr.final_distance < cfg.success_radius).float().mean().item() > 0.9
