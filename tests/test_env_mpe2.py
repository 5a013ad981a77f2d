"""Our batched physics against Farama mpe2 simple_spread_v3, step by step, in float64.

For N = 2, 3 and 5 agents and both backends (the compiled numba step and the torch reference,
lga.env.physics): positions and velocities to 1e-9, contact indicators exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mpe2 import simple_spread_v3

from lga.config import EnvConfig
from lga.env.navenv import NavEnv
from lga.env.physics import to_mpe2_action

HORIZON = 25
EPISODES = {2: 80, 3: 100, 5: 40}  # per N; crowded halves make every N collide often


def scenes(rng: np.random.Generator, n: int, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Half uniform starts, half crowded starts (agents within about 0.25 of each other)."""
    pos = rng.uniform(-1, 1, size=(episodes, n, 2))
    crowded = episodes // 2
    pos[:crowded] = rng.uniform(-0.12, 0.12, size=(crowded, n, 2)) + rng.uniform(-0.5, 0.5, (crowded, 1, 2))
    landmarks = rng.uniform(-1, 1, size=(episodes, n, 2))
    return pos, landmarks


def mpe2_episode(pos0: np.ndarray, landmarks: np.ndarray, actions: np.ndarray, seed: int):
    n = pos0.shape[0]
    env = simple_spread_v3.parallel_env(N=n, continuous_actions=True, max_cycles=HORIZON)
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


@pytest.fixture(scope="module", params=sorted(EPISODES))
def reference(request):
    """Scenes, actions and mpe2's rollout of them for one N (computed once per module)."""
    n = request.param
    rng = np.random.default_rng(1234 + n)
    pos0, landmarks = scenes(rng, n, EPISODES[n])
    actions = rng.uniform(-1.3, 1.3, size=(EPISODES[n], HORIZON, n, 2))  # beyond [-1, 1]: clipping
    ref = [mpe2_episode(pos0[e], landmarks[e], actions[e], seed=e) for e in range(EPISODES[n])]
    return (n, pos0, landmarks, actions,
            np.stack([r[0] for r in ref]), np.stack([r[1] for r in ref]), np.stack([r[2] for r in ref]))


def ours(reference, backend: str):
    n, pos0, landmarks, actions = reference[:4]
    env = NavEnv(EnvConfig(n_agents=n, n_goals=n), batch_size=len(pos0), dtype=torch.float64,
                 backend=backend)
    env.reset(seed=0, options={"agent_pos": pos0, "landmark_pos": landmarks})
    pos, vel, hits = [], [], []
    for t in range(HORIZON):
        out = env.step(torch.from_numpy(actions[:, t]))
        pos.append(env.state.pos.numpy().copy())
        vel.append(env.state.vel.numpy().copy())
        hits.append(out.collisions.numpy().copy())
    return np.stack(pos, 1), np.stack(vel, 1), np.stack(hits, 1)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_positions_velocities_and_contacts_match_mpe2(reference, backend):
    ref_pos, ref_vel, ref_hits = reference[4:]
    our_pos, our_vel, our_hits = ours(reference, backend)
    np.testing.assert_allclose(our_pos, ref_pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(our_vel, ref_vel, rtol=0, atol=1e-9)
    assert ref_hits.sum() > 100, "the crowded starts must produce collisions for the test to bite"
    np.testing.assert_array_equal(our_hits, ref_hits)


def test_mpe2_action_mapping_is_exact():
    u = np.array([[0.3, -0.7], [-1.0, 1.0], [0.0, 0.0]])
    a = to_mpe2_action(u)
    np.testing.assert_array_equal(a[:, 2] - a[:, 1], u[:, 0])
    np.testing.assert_array_equal(a[:, 4] - a[:, 3], u[:, 1])
    assert (a >= 0).all() and (a <= 1).all() and (a[:, 0] == 0).all()
