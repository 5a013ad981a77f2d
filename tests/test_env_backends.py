"""The two backends of NavEnv: the numba fast path against the torch reference (lga.env.physics)
within the documented tolerance, each deterministic, the same scenes and observations on both,
whole-episode rollouts equal to the step-by-step ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lga.config import EnvConfig, scenario_config
from lga.env.expert import PDExpert
from lga.env.fast import NumbaPhysics
from lga.env.navenv import NavEnv
from lga.env.physics import observe
from lga.env.physics import step as reference_step
from lga.env.rollout import rollout, rollout_stepwise

# The documented agreement (lga.env.navenv): one step from the same state, and whole episodes.
PER_STEP = {torch.float32: 1e-5, torch.float64: 1e-12}
PER_EPISODE = {torch.float32: 1e-4, torch.float64: 1e-9}


def _bytes(t: torch.Tensor) -> bytes:
    """Exact bytes (unlike torch.equal, they tell -0.0 from 0.0)."""
    return t.detach().contiguous().numpy().tobytes()


def _crowded_start(batch: int, n: int, seed: int) -> torch.Tensor:
    """Agents within about 0.3 of each other, so that contact forces act from the first step."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(batch, 1, 2, generator=g, dtype=torch.float64) - 0.5
    return centre + 0.1 * torch.randn(batch, n, 2, generator=g, dtype=torch.float64) * (n ** 0.5)


def _actions(batch: int, n: int, steps: int, seed: int, dtype: torch.dtype) -> list[torch.Tensor]:
    """Random actions beyond [-1, 1] (so clipping is exercised)."""
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(batch, n, 2, generator=g, dtype=torch.float64) * 2.6 - 1.3).to(dtype)
            for _ in range(steps)]


def _episode(env: NavEnv, seed: int) -> tuple[list[tuple[torch.Tensor, ...]], int]:
    """A crowded scene and random actions: per step (obs, reward, contacts, pos, vel), and the
    number of contacts seen."""
    b, n = env.batch_size, env.config.n_agents
    env.reset(seed=seed, options={"agent_pos": _crowded_start(b, n, seed)})
    record = []
    for action in _actions(b, n, env.config.horizon, seed, env.dtype):
        out = env.step(action)
        record.append((out.obs, out.reward, out.collisions, env.state.pos, env.state.vel))
    return record, sum(int(r[2].sum()) for r in record)


def _assert_close(got: torch.Tensor, want: torch.Tensor, atol: float) -> None:
    np.testing.assert_allclose(got.double().numpy(), want.double().numpy(), rtol=0, atol=atol)


@pytest.mark.parametrize("n,k", [(2, 2), (3, 5), (5, 5), (8, 10)])
def test_backends_agree_over_a_crowded_float64_episode(n, k):
    cfg = EnvConfig(n_agents=n, n_goals=k)
    (fast, contacts), (reference, _) = (
        _episode(NavEnv(cfg, batch_size=67, dtype=torch.float64, backend=b), seed=n)
        for b in ("numba", "torch"))
    assert contacts > 100  # the contact forces are exercised
    for got, want in zip(fast, reference, strict=True):
        assert torch.equal(got[2], want[2])
        for g, w in zip(got[:2] + got[3:], want[:2] + want[3:], strict=True):
            _assert_close(g, w, PER_EPISODE[torch.float64])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,batch", [(3, 1), (3, 67), (20, 100)])
def test_each_step_agrees_with_the_reference_from_the_same_state(n, batch, dtype):
    """One step at a time, the reference run from the fast path's state (N = 20, B = 100 spans
    several tiles, the last one partial)."""
    cfg = EnvConfig(n_agents=n, n_goals=n)
    env = NavEnv(cfg, batch_size=batch, dtype=dtype, backend="numba")
    env.reset(seed=1, options={"agent_pos": _crowded_start(batch, n, 1)})
    contacts = 0
    for action in _actions(batch, n, 10, seed=1, dtype=dtype):
        s = env.state
        want = reference_step(s.pos, s.vel, action, s.goals, s.assignment, cfg)
        out = env.step(action)
        assert torch.equal(out.collisions, want.contacts)
        contacts += int(want.contacts.sum())
        for got, ref in ((env.state.pos, want.pos), (env.state.vel, want.vel), (out.obs, want.obs),
                         (out.reward, want.reward)):
            _assert_close(got, ref, PER_STEP[dtype])
    assert contacts > 0


def test_backends_agree_over_the_papers_float32_episodes():
    fast, reference = (rollout(NavEnv(batch_size=256, backend=b), PDExpert(), seed=0, noise=0.1)
                       for b in ("numba", "torch"))
    assert torch.equal(fast.collisions, reference.collisions) and int(fast.collisions.sum()) > 0
    for name in ("observations", "rewards", "positions", "final_distance"):
        _assert_close(getattr(fast, name), getattr(reference, name), PER_EPISODE[torch.float32])


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_each_backend_is_deterministic(backend):
    runs = [rollout(NavEnv(EnvConfig(n_agents=5, n_goals=5), batch_size=40, backend=backend),
                    PDExpert(), seed=3, noise=0.1) for _ in range(2)]
    for name in vars(runs[0]):
        assert _bytes(getattr(runs[0], name)) == _bytes(getattr(runs[1], name)), name


def test_the_scene_and_its_observation_are_the_same_on_every_backend():
    """The scene is drawn on the CPU in the documented order (uniform starts, landmarks, then the
    assignment's sort keys, from one float64 draw), whatever the backend; the observation is
    exact data movement and subtraction on both, down to the sign of a zero."""
    cfg = EnvConfig(n_agents=4, n_goals=6, arena=1.5)
    b = 50
    g = torch.Generator().manual_seed(9)
    draws = torch.rand(b * (4 + 6) * 2 + b * 6, generator=g, dtype=torch.float64)
    scene = ((draws[:b * 20] * 2 - 1) * cfg.arena).float()
    z = torch.argsort(draws[b * 20:].view(b, 6), dim=1)[:, :4]
    for backend in ("numba", "torch"):
        env = NavEnv(cfg, batch_size=b, backend=backend)
        obs, goals = env.reset(seed=9)
        assert _bytes(env.state.pos) == _bytes(scene[:b * 8].view(b, 4, 2))
        assert _bytes(goals) == _bytes(scene[b * 8:].view(b, 6, 2))
        assert torch.equal(env.state.assignment, z)
        assert _bytes(obs) == _bytes(observe(env.state.pos, env.state.vel))
    pos = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]]])  # agents 0 and 2 share x = 0
    vel = torch.tensor([[[-0.0, 1.0], [0.25, -0.5], [0.0, 0.0]]])
    fast = NumbaPhysics(EnvConfig(), 1, torch.float32).observe(pos, vel)
    assert _bytes(fast) == _bytes(observe(pos, vel))


def test_a_state_changed_from_outside_is_stepped_from():
    outs = []
    for backend in ("numba", "torch"):
        env = NavEnv(batch_size=9, backend=backend)
        env.reset(seed=4)
        env.step(torch.full((9, 3, 2), 0.5))
        env.state.pos.add_(0.05)  # in place
        env.state.vel = torch.zeros(3, 9, 2).transpose(0, 1)  # a new tensor, not contiguous
        outs.append((env.step(torch.full((9, 3, 2), -0.5)), env.state.pos.clone()))
    (fast, fast_pos), (reference, reference_pos) = outs
    for got, want in ((fast.obs, reference.obs), (fast.reward, reference.reward),
                      (fast_pos, reference_pos)):
        _assert_close(got, want, PER_STEP[torch.float32])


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


def test_backend_choice():
    with pytest.raises(ValueError, match="backend='jax'"):
        NavEnv(backend="jax")
    assert NavEnv(backend="auto").backend == "numba"
    assert NavEnv(dtype=torch.float64).backend == "numba"
    assert NavEnv(backend="torch").backend == "torch"
    assert NavEnv(dtype=torch.bfloat16).backend == "torch"  # auto: the reference where numba cannot run
    with pytest.raises(ValueError, match="backend='numba' needs a CPU float32 / float64"):
        NavEnv(dtype=torch.float16, backend="numba")


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("n,k,dtype", [(3, 3, torch.float32), (5, 7, torch.float64)])
def test_whole_episode_rollout_equals_the_step_by_step_one(backend, n, k, dtype):
    cfg = EnvConfig(n_agents=n, n_goals=k)
    fast_env = NavEnv(cfg, batch_size=33, dtype=dtype, backend=backend)
    slow_env = NavEnv(cfg, batch_size=33, dtype=dtype, backend=backend)
    fast = rollout(fast_env, PDExpert(), seed=5, noise=0.1)
    slow = rollout_stepwise(slow_env, PDExpert(), seed=5, noise=0.1)
    for name in vars(slow):
        assert _bytes(getattr(fast, name)) == _bytes(getattr(slow, name)), name
    assert int(slow.collisions.sum()) > 0
    for name in ("pos", "vel", "goals", "assignment"):
        assert _bytes(getattr(fast_env.state, name)) == _bytes(getattr(slow_env.state, name)), name
    with pytest.raises(RuntimeError, match="reset"):
        fast_env.step(torch.zeros(33, n, 2, dtype=dtype))


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("scenario,options", [("swap", None), ("relay", None), ("moving", None),
                                              ("static", {"schedule": [(0, [0, 1, 2]), (9, [2, 0, 1])]})])
def test_rollout_with_moving_goals_equals_the_step_by_step_one(backend, scenario, options):
    cfg = scenario_config(scenario)
    fast = rollout(NavEnv(cfg, batch_size=20, backend=backend), PDExpert(), seed=3, options=options,
                   noise=0.1)
    slow = rollout_stepwise(NavEnv(cfg, batch_size=20, backend=backend), PDExpert(), seed=3,
                            options=options, noise=0.1)
    for name in vars(slow):
        assert _bytes(getattr(fast, name)) == _bytes(getattr(slow, name)), name
    assert (fast.assignments[:, 1:] != fast.assignments[:, :-1]).any() or scenario == "moving"
