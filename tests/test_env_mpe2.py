"""Our batched physics against Farama mpe2 simple_spread_v3, step by step, in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mpe2 import simple_spread_v3

from lga.config import EnvConfig
from lga.env import NavEnv, to_mpe2_action

N = 3
EPISODES = 200


def scenes(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Half uniform starts, half crowded starts (agents within 0.25 of each other)."""
    pos = rng.uniform(-1, 1, size=(EPISODES, N, 2))
    crowded = EPISODES // 2
    pos[:crowded] = rng.uniform(-0.12, 0.12, size=(crowded, N, 2)) + rng.uniform(-0.5, 0.5, (crowded, 1, 2))
    landmarks = rng.uniform(-1, 1, size=(EPISODES, N, 2))
    return pos, landmarks


def mpe2_episode(pos0: np.ndarray, landmarks: np.ndarray, actions: np.ndarray, seed: int):
    env = simple_spread_v3.parallel_env(N=N, continuous_actions=True, max_cycles=25)
    env.reset(seed=seed)
    world = env.unwrapped.world
    scenario = env.unwrapped.scenario
    for i, agent in enumerate(world.agents):
        agent.state.p_pos = pos0[i].copy()
        agent.state.p_vel = np.zeros(2)
    for k, lm in enumerate(world.landmarks):
        lm.state.p_pos = landmarks[k].copy()
    pos, vel, hits = [], [], []
    for t in range(actions.shape[0]):
        a = to_mpe2_action(actions[t])
        env.step({agent: a[i] for i, agent in enumerate(env.agents)})
        pos.append(np.stack([ag.state.p_pos for ag in world.agents]))
        vel.append(np.stack([ag.state.p_vel for ag in world.agents]))
        hits.append([sum(scenario.is_collision(o, ag) for o in world.agents if o is not ag)
                     for ag in world.agents])
    env.close()
    return np.array(pos), np.array(vel), np.array(hits)


@pytest.fixture(scope="module")
def rollouts():
    rng = np.random.default_rng(1234)
    pos0, landmarks = scenes(rng)
    actions = rng.uniform(-1.3, 1.3, size=(EPISODES, 25, N, 2))  # beyond [-1, 1] to test clipping
    ours = NavEnv(EnvConfig(), batch_size=EPISODES, dtype=torch.float64)
    ours.reset(seed=0, options={"agent_pos": pos0, "landmark_pos": landmarks})
    our_pos, our_vel, our_hits = [], [], []
    for t in range(25):
        out = ours.step(torch.from_numpy(actions[:, t]))
        our_pos.append(ours.state.pos.numpy().copy())
        our_vel.append(ours.state.vel.numpy().copy())
        our_hits.append(out.collisions.numpy().copy())
    ref = [mpe2_episode(pos0[e], landmarks[e], actions[e], seed=e) for e in range(EPISODES)]
    return (np.stack(our_pos, 1), np.stack(our_vel, 1), np.stack(our_hits, 1),
            np.stack([r[0] for r in ref]), np.stack([r[1] for r in ref]), np.stack([r[2] for r in ref]))


def test_positions_and_velocities_match_mpe2(rollouts):
    our_pos, our_vel, _, ref_pos, ref_vel, _ = rollouts
    np.testing.assert_allclose(our_pos, ref_pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(our_vel, ref_vel, rtol=0, atol=1e-9)


def test_collision_indicator_matches_mpe2(rollouts):
    _, _, our_hits, _, _, ref_hits = rollouts
    assert ref_hits.sum() > 100, "the crowded starts must produce collisions for the test to bite"
    np.testing.assert_array_equal(our_hits, ref_hits)


def test_mpe2_action_mapping_is_exact():
    u = np.array([[0.3, -0.7], [-1.0, 1.0], [0.0, 0.0]])
    a = to_mpe2_action(u)
    np.testing.assert_array_equal(a[:, 2] - a[:, 1], u[:, 0])
    np.testing.assert_array_equal(a[:, 4] - a[:, 3], u[:, 1])
    assert (a >= 0).all() and (a <= 1).all() and (a[:, 0] == 0).all()
