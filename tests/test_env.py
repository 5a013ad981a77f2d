"""The batched environment: determinism, scripted scenes, observation, reward, shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lga.config import EnvConfig
from lga.env.navenv import NavEnv, all_goal_inputs, assigned_goal, observe, policy_input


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


# --- the fused (numba) step against the torch formulation, byte for byte -----------------------

def _bytes(t: torch.Tensor) -> bytes:
    """Exact bytes (unlike torch.equal, they tell -0.0 from 0.0)."""
    return t.detach().contiguous().numpy().tobytes()


def _crowded_start(batch: int, n: int, seed: int) -> torch.Tensor:
    """Agents within about 0.3 of each other, so that contact forces act from the first step."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(batch, 1, 2, generator=g, dtype=torch.float64) - 0.5
    return centre + 0.1 * torch.randn(batch, n, 2, generator=g, dtype=torch.float64) * (n ** 0.5)


def _random_episode(env: NavEnv, steps: int, seed: int) -> tuple[list[tuple[bytes, ...]], int]:
    """Reset to a crowded scene, then random actions (beyond [-1, 1], to test clipping); the
    bytes of everything the env returns and holds, and the number of contacts seen."""
    b, n = env.batch_size, env.config.n_agents
    g = torch.Generator().manual_seed(seed)
    obs, goals = env.reset(seed=seed, options={"agent_pos": _crowded_start(b, n, seed)})
    record, contacts = [(_bytes(obs), _bytes(goals))], 0
    for _ in range(steps):
        action = (torch.rand(b, n, 2, generator=g, dtype=torch.float64) * 2.6 - 1.3).to(env.dtype)
        out = env.step(action)
        contacts += int(out.collisions.sum())
        record.append(tuple(_bytes(t) for t in (out.obs, out.goals, out.reward, out.collisions,
                                                env.state.pos, env.state.vel)))
    return record, contacts


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,k", [(2, 2), (3, 3), (3, 5), (5, 5), (8, 10)])
def test_fused_step_equals_the_torch_formulation_bit_for_bit(n, k, dtype):
    cfg = EnvConfig(n_agents=n, n_goals=k)
    fused = NavEnv(cfg, batch_size=67, dtype=dtype, backend="numba")
    reference = NavEnv(cfg, batch_size=67, dtype=dtype, backend="torch")
    assert fused.backend == "numba" and reference.backend == "torch"
    (got, _), (want, contacts) = _random_episode(fused, 25, seed=n), _random_episode(reference, 25, seed=n)
    assert contacts > 100  # the contact forces are exercised
    assert got == want


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("n,batch", [(20, 300), (3, 8192), (10, 8192)])
def test_fused_step_over_several_tiles_and_chunks(n, batch, threads):
    """Several tiles, several chunks; softplus of the near pairs only (one thread: a long buffer
    with a tail of 8 at N = 20, B = 300) or of every pair in one call (two threads)."""
    cfg = EnvConfig(n_agents=n, n_goals=n)
    fused = NavEnv(cfg, batch_size=batch, backend="numba")
    assert fused._tile < batch or len(fused._chunks) > 1  # the case under test
    reference = NavEnv(cfg, batch_size=batch, backend="torch")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        assert _random_episode(fused, 4, seed=1)[0] == _random_episode(reference, 4, seed=1)[0]
    finally:
        torch.set_num_threads(before)


def test_fused_observation_keeps_the_sign_of_zero_offsets():
    """Agents 0 and 2 share x = 0: their x offsets are +0.0 or -0.0, as the torch formulation's."""
    scene = {"agent_pos": [[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]], "landmark_pos": [[0.9, 0.9]] * 3}
    records = []
    for backend in ("numba", "torch"):
        env = NavEnv(batch_size=2, backend=backend)
        obs, _ = env.reset(seed=0, options=scene)
        out = env.step(torch.zeros(2, 3, 2))
        records.append((_bytes(obs), _bytes(out.obs)))
    assert records[0] == records[1]


def test_fused_step_follows_a_state_changed_from_outside():
    envs = [NavEnv(batch_size=9, backend=b) for b in ("numba", "torch")]
    records = []
    for env in envs:
        env.reset(seed=4)
        env.step(torch.full((9, 3, 2), 0.5))
        env.state.pos.add_(0.05)  # in place: the cached pair geometry must not be reused
        env.state.vel = torch.zeros_like(env.state.vel)  # a new tensor
        out = env.step(torch.full((9, 3, 2), -0.5))
        records.append([_bytes(t) for t in (out.obs, out.reward, env.state.pos, env.state.vel)])
    assert records[0] == records[1]


def test_gradients_flow_through_the_step_on_either_backend():
    grads = []
    for backend in ("numba", "torch"):
        env = NavEnv(batch_size=4, dtype=torch.float64, backend=backend)
        env.reset(seed=0, options={"agent_pos": [[0.0, 0.0], [0.2, 0.0], [0.0, 0.25]]})
        action = torch.full((4, 3, 2), 0.3, dtype=torch.float64, requires_grad=True)
        out = env.step(action)
        env.step(torch.zeros(4, 3, 2, dtype=torch.float64)).reward.sum().backward()
        grads.append((action.grad.clone(), out.obs.detach()))
    assert torch.equal(grads[0][0], grads[1][0]) and grads[0][0].abs().sum() > 0
    assert torch.equal(grads[0][1], grads[1][1])


def test_an_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend='jax'"):
        NavEnv(backend="jax")
    assert NavEnv(backend="auto").backend == "numba"


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("n,k,dtype", [(3, 3, torch.float32), (5, 7, torch.float64)])
def test_whole_episode_rollout_equals_the_step_by_step_one(backend, n, k, dtype):
    from lga.env.expert import PDExpert
    from lga.env.rollout import rollout, rollout_stepwise

    cfg = EnvConfig(n_agents=n, n_goals=k)
    fast_env = NavEnv(cfg, batch_size=33, dtype=dtype, backend=backend)
    slow_env = NavEnv(cfg, batch_size=33, dtype=dtype, backend="torch")
    fast = rollout(fast_env, PDExpert(), seed=5, noise=0.1)
    slow = rollout_stepwise(slow_env, PDExpert(), seed=5, noise=0.1)
    for name in vars(slow):
        assert _bytes(getattr(fast, name)) == _bytes(getattr(slow, name)), name
    assert int(slow.collisions.sum()) > 0
    for name in ("pos", "vel", "goals", "assignment"):
        assert _bytes(getattr(fast_env.state, name)) == _bytes(getattr(slow_env.state, name)), name
    with pytest.raises(RuntimeError, match="reset"):
        fast_env.step(torch.zeros(33, n, 2, dtype=dtype))


def test_scaled_config_keeps_the_papers_density_and_crossing_time():
    from lga.env.navenv import scaled_env_config

    assert scaled_env_config(3) == EnvConfig() and scaled_env_config(2).arena == 1.0
    cfg = scaled_env_config(12, n_goals=14, collision_penalty=0.5)
    assert cfg.arena == pytest.approx(2.0) and cfg.horizon == 50  # sqrt(12 / 3) = 2
    assert (cfg.n_agents, cfg.n_goals, cfg.collision_penalty) == (12, 14, 0.5)
    # agents per unit area as in the paper's arena
    assert cfg.n_agents / (2 * cfg.arena) ** 2 == pytest.approx(3 / 4)
    env = NavEnv(cfg, batch_size=500)
    obs, goals = env.reset(seed=0)
    assert goals.abs().max() <= cfg.arena and goals.abs().max() > 0.9 * cfg.arena


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,batch", [(3, 5), (5, 1)])
def test_small_batch_one_call_step_equals_the_torch_formulation(n, batch, dtype):
    cfg = EnvConfig(n_agents=n, n_goals=n + 1)
    fused = NavEnv(cfg, batch_size=batch, dtype=dtype, backend="numba")
    reference = NavEnv(cfg, batch_size=batch, dtype=dtype, backend="torch")
    (got, _), (want, contacts) = _random_episode(fused, 25, seed=2), _random_episode(reference, 25, seed=2)
    assert got == want and contacts > 0
    if not fused._sqrt_address:
        pytest.skip("the one-call step is not available on this machine (the four-pass one was tested)")


def test_scene_kernel_refuses_tied_keys():
    from lga.env.kernels import scene_kernel

    draws = np.concatenate([np.full(2 * (3 + 3), 0.5), [0.3, 0.7, 0.3]])  # keys 0 and 2 tie
    pos, goals = np.empty((1, 3, 2), np.float32), np.empty((1, 3, 2), np.float32)
    z = np.empty((1, 3), np.int64)
    assert not scene_kernel(draws, 1.0, pos, goals, z)
    draws[-1] = 0.1
    assert scene_kernel(draws, 1.0, pos, goals, z) and z.tolist() == [[2, 0, 1]]


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("scenario,options", [("swap", None), ("relay", None), ("moving", None),
                                              ("static", {"schedule": [(0, [0, 1, 2]), (9, [2, 0, 1])]})])
def test_rollout_with_moving_goals_equals_the_step_by_step_one(backend, scenario, options):
    from lga.config import scenario_config
    from lga.env.expert import PDExpert
    from lga.env.rollout import rollout, rollout_stepwise

    cfg = scenario_config(scenario)
    fast = rollout(NavEnv(cfg, batch_size=20, backend=backend), PDExpert(), seed=3, options=options,
                   noise=0.1)
    slow = rollout_stepwise(NavEnv(cfg, batch_size=20, backend="torch"), PDExpert(), seed=3,
                            options=options, noise=0.1)
    for name in vars(slow):
        assert _bytes(getattr(fast, name)) == _bytes(getattr(slow, name)), name
    assert (fast.assignments[:, 1:] != fast.assignments[:, :-1]).any() or scenario == "moving"


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_an_action_of_the_wrong_shape_is_refused_by_both_backends(backend: str):
    env = NavEnv(batch_size=4, backend=backend)
    env.reset(seed=0)
    for bad in (torch.zeros(3, 2), torch.zeros(1, 3, 2), torch.zeros(4, 3, 5)):
        with pytest.raises(ValueError, match=r"action has shape .*expected \(4, 3, 2\)"):
            env.step(bad)
    env.step(torch.zeros(4, 3, 2))
