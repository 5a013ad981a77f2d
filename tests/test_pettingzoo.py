"""The PettingZoo adapter: API compliance, determinism, rendering, hidden assignment, and
agreement with the batched core NavEnv."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from lga.config import EnvConfig
from lga.env.navenv import NavEnv
from lga.env.pettingzoo import NavParallelEnv

HORIZON = EnvConfig().horizon


def assert_same(a: Any, b: Any) -> None:
    """Exact equality of nested tuples / dicts of arrays / scalars."""
    if isinstance(a, tuple | list):
        assert isinstance(b, tuple | list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    else:
        assert a == b


def seeded_actions(env: NavParallelEnv, seed: int) -> None:
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)


def test_parallel_api() -> None:
    env = NavParallelEnv()
    parallel_api_test(env, num_cycles=1000)
    env.close()


def test_spaces_cached_and_shaped() -> None:
    cfg = EnvConfig()
    env = NavParallelEnv(cfg)
    assert env.possible_agents == [f"agent_{i}" for i in range(cfg.n_agents)]
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.observation_space(a).shape == (cfg.obs_dim,)
        assert env.observation_space(a).dtype == np.float32
        assert env.action_space(a).shape == (2,)
        np.testing.assert_array_equal(env.action_space(a).low, -1.0)
        np.testing.assert_array_equal(env.action_space(a).high, 1.0)
    obs, _ = env.reset(seed=0)
    for a in env.possible_agents:
        assert env.observation_space(a).contains(obs[a])
    assert env.state_space.contains(env.state())


def test_truncation_at_horizon() -> None:
    env = NavParallelEnv()
    env.reset(seed=1)
    seeded_actions(env, 0)
    for t in range(1, HORIZON + 1):
        actions = {a: env.action_space(a).sample() for a in env.agents}
        _, _, term, trunc, _ = env.step(actions)
        assert not any(term.values())
        assert all(trunc.values()) == (t == HORIZON)
        assert any(trunc.values()) == (t == HORIZON)
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({a: np.zeros(2, np.float32) for a in env.possible_agents})


def run_episode(env: NavParallelEnv, seed: int, action_seed: int) -> list[Any]:
    trace: list[Any] = [env.reset(seed=seed)]
    seeded_actions(env, action_seed)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        trace.append(env.step(actions))
    return trace


def test_multi_step_determinism() -> None:
    t1 = run_episode(NavParallelEnv(), seed=7, action_seed=3)
    t2 = run_episode(NavParallelEnv(), seed=7, action_seed=3)
    assert len(t1) == len(t2) == HORIZON + 1
    for s1, s2 in zip(t1, t2, strict=True):
        assert_same(s1, s2)
    # The check can fail: another scene seed gives other observations.
    t3 = run_episode(NavParallelEnv(), seed=8, action_seed=3)
    with pytest.raises(AssertionError):
        assert_same(t1[0][0], t3[0][0])


def test_reset_seed_and_continuation() -> None:
    env = NavParallelEnv()
    first, _ = env.reset(seed=5)
    second, _ = env.reset()  # no seed: the generator continues, a new scene
    again, _ = env.reset(seed=5)
    assert_same(first, again)
    assert not np.array_equal(first["agent_0"], second["agent_0"])
    # Unknown option keys (PettingZoo's API test passes {"options": 1}) are ignored.
    ignored, _ = env.reset(seed=5, options={"options": 1})
    assert_same(first, ignored)


# A scripted scene: agents well apart from each other and from every landmark.
AGENT_POS = [[-1.0, -1.0], [0.0, 1.0], [1.0, -0.5]]
LANDMARK_POS = [[0.5, 0.5], [-0.5, -0.2], [-1.0, 0.6]]
ASSIGNMENT = [2, 0, 1]


def pixel(frame: np.ndarray, xy: list[float], extent: float = 1.5) -> tuple[int, ...]:
    """Colour of the pixel at world point xy in a frame showing [-extent, extent]^2."""
    h, w, _ = frame.shape
    col = int((xy[0] + extent) / (2 * extent) * w)
    row = int((extent - xy[1]) / (2 * extent) * h)
    return tuple(int(c) for c in frame[row, col])


def test_render_colours_agents_like_their_landmarks() -> None:
    env = NavParallelEnv(render_mode="rgb_array", render_size=300)
    env.reset(seed=0, options={"agent_pos": AGENT_POS, "landmark_pos": LANDMARK_POS,
                               "assignment": ASSIGNMENT})
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.dtype == np.uint8 and frame.shape == (300, 300, 3)
    background = pixel(frame, [1.4, 1.4])
    agent_colours = []
    for i, p in enumerate(AGENT_POS):
        colour = pixel(frame, p)
        assert colour != background
        assert colour == pixel(frame, LANDMARK_POS[ASSIGNMENT[i]])
        agent_colours.append(colour)
    assert len(set(agent_colours)) == len(AGENT_POS)
    # Still the same colours after a step (agents barely move in one step).
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    frame = env.render()
    assert frame is not None
    assert [pixel(frame, p) for p in AGENT_POS] == agent_colours


def test_render_autoscales_to_contain_entities() -> None:
    env = NavParallelEnv(render_mode="rgb_array", render_size=200)
    scene = {"landmark_pos": LANDMARK_POS, "assignment": ASSIGNMENT}
    env.reset(seed=0, options={"agent_pos": AGENT_POS, **scene})
    frame = env.render()
    assert frame is not None
    colour = np.array(pixel(frame, AGENT_POS[0]))  # agent_0's colour, in the default view
    env.reset(seed=0, options={"agent_pos": [[3.0, 0.0], [0.0, 0.0], [-0.5, 0.5]], **scene})
    frame = env.render()
    assert frame is not None and frame.shape == (200, 200, 3)
    mask = (frame == colour).all(axis=-1)
    disc_area = np.pi * (0.15 * 200 / (2 * 3.15)) ** 2  # view at least [-3.15, 3.15]^2
    assert mask.sum() > 0.5 * disc_area  # agent_0 is drawn
    assert mask[:, 100:].sum() > 0.5 * disc_area  # on the right, where it is
    assert not mask[:, -1].any()  # and its disc is not cut by the image edge


def test_render_without_mode_warns() -> None:
    env = NavParallelEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render mode"):
        assert env.render() is None


def test_observation_hides_assignment() -> None:
    cfg = EnvConfig()
    scene = {"agent_pos": AGENT_POS, "landmark_pos": LANDMARK_POS}
    env_a = NavParallelEnv(cfg)
    env_b = NavParallelEnv(cfg)
    obs_a, info_a = env_a.reset(seed=0, options={**scene, "assignment": [0, 1, 2]})
    obs_b, info_b = env_b.reset(seed=0, options={**scene, "assignment": [2, 0, 1]})
    for a in env_a.possible_agents:
        assert obs_a[a].shape == (cfg.obs_dim,)
        np.testing.assert_array_equal(obs_a[a], obs_b[a])
        np.testing.assert_array_equal(info_a[a]["goals"], np.asarray(LANDMARK_POS, np.float32))
        np.testing.assert_array_equal(info_a[a]["goals"], info_b[a]["goals"])
        assert not np.array_equal(info_a[a]["goal"], info_b[a]["goal"])
    np.testing.assert_array_equal(info_b["agent_0"]["goal"], np.float32(LANDMARK_POS[2]))
    # The dynamics ignore the assignment: same actions, same observations; rewards differ.
    seeded_actions(env_a, 11)
    seeded_actions(env_b, 11)
    rewards_differ = False
    while env_a.agents:
        act_a = {a: env_a.action_space(a).sample() for a in env_a.agents}
        act_b = {a: env_b.action_space(a).sample() for a in env_b.agents}
        o_a, r_a, _, _, _ = env_a.step(act_a)
        o_b, r_b, _, _, _ = env_b.step(act_b)
        assert_same(o_a, o_b)
        rewards_differ |= r_a != r_b
    assert rewards_differ


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_agrees_with_core_navenv(dtype: torch.dtype) -> None:
    cfg = EnvConfig()
    env = NavParallelEnv(cfg, dtype=dtype)
    core = NavEnv(cfg, batch_size=1, dtype=dtype)
    obs, infos = env.reset(seed=42)
    core_obs, core_goals = core.reset(seed=42)
    agents = env.possible_agents
    np.testing.assert_array_equal(np.stack([obs[a] for a in agents]), core_obs[0].numpy())
    np.testing.assert_array_equal(infos["agent_0"]["goals"], core_goals[0].numpy())
    rng = np.random.default_rng(0)
    for _ in range(HORIZON):
        u = rng.uniform(-1.2, 1.2, size=(cfg.n_agents, 2))  # also exercises clipping
        obs, rew, _, trunc, infos = env.step({a: u[i] for i, a in enumerate(agents)})
        res = core.step(torch.as_tensor(u[None], dtype=dtype))
        np.testing.assert_array_equal(np.stack([obs[a] for a in agents]), res.obs[0].numpy())
        np.testing.assert_array_equal([rew[a] for a in agents], res.reward[0].numpy())
        assert [infos[a]["collisions"] for a in agents] == res.collisions[0].tolist()
        assert all(v == res.done for v in trunc.values())
        assert obs["agent_0"].dtype == env.observation_space("agent_0").dtype
