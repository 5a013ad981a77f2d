"""Goal dynamics (lga.env.scenarios): static stays the paper's task; swap, moving and
relay follow their documented processes; the assignment is injective at every step; the expert
follows the goal it holds; schedules re-task at the given steps; bad input is refused."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lga.config import SCENARIOS, EnvConfig, scenario_config
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.data.generate import generate_demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.physics import assigned_goal
from lga.env.rollout import Trajectories, rollout


def expert_rollout(config: EnvConfig, episodes: int, seed: int = 0, **kwargs) -> Trajectories:
    return rollout(NavEnv(config, batch_size=episodes), PDExpert(), seed=seed, noise=0.1, **kwargs)


# the scenarios that keep z^0's kind (injective here, K >= N); gather and handoff share landmarks
# (tests/test_sharing_scenarios.py)
ONE_GOAL_EACH = tuple(name for name in SCENARIOS if name not in ("gather", "handoff"))


def switches(z: torch.Tensor) -> torch.Tensor:
    """z^{t+1} != z^t per agent  [B, H-1, N]; z [B, H, N]."""
    return z[:, 1:] != z[:, :-1]


# ------------------------------------------------------------------------------------- static


def test_static_datasets_are_those_of_the_format1_code():
    """tests/data/v1_seed7.npz was written by the format-1 code before scenarios existed: the
    same seed gives the same scenes and labels exactly, and the same physics up to float32
    rounding (which differs between CPUs' vector units, hence a tolerance, not a checksum)."""
    old = Demonstrations.load(Path(__file__).parent / "data" / "v1_seed7.npz").arrays()
    demos = generate_demonstrations(24, seed=7)
    new = {"observations": demos.step_observations(), "actions": demos.actions, "goals": demos.step_goals(),
           "rewards": demos.rewards, "assignments": demos.hidden_assignments}
    assert sorted(old) == sorted(new)
    for key in ("goals", "assignments"):
        np.testing.assert_array_equal(new[key], old[key])
    for key in ("observations", "actions", "rewards"):
        np.testing.assert_allclose(new[key], old[key], rtol=0, atol=1e-4)
    assert scenario_config() == EnvConfig()


def test_scenario_draws_do_not_shift_the_scene_or_the_noise():
    # A swap scenario that never fires and landmarks that move at speed 0 still draw from the
    # scenario's generator every episode and step: the data must be the static data, bit for bit.
    static = generate_demonstrations(30, seed=11).arrays()
    for cfg in (EnvConfig(scenario="swap", swap_rate=0.0),
                EnvConfig(scenario="moving", speed_min=0.0, speed_max=0.0)):
        assert checksum(generate_demonstrations(30, seed=11, env_config=cfg).arrays()) == checksum(static)
    # With dynamics on, the starting scene of a seed is still the static one.
    for name in ("swap", "moving"):
        env, ref = NavEnv(EnvConfig(scenario=name), batch_size=8), NavEnv(batch_size=8)
        assert all(torch.equal(a, b) for a, b in zip(env.reset(seed=4), ref.reset(seed=4), strict=True))
        assert torch.equal(env.state.assignment, ref.state.assignment)


@pytest.mark.parametrize("name", SCENARIOS)
def test_deterministic_in_the_seed(name):
    cfg = scenario_config(name, horizon=12)
    a, b, c = (checksum(generate_demonstrations(16, seed=s, env_config=cfg).arrays()) for s in (1, 1, 2))
    assert a == b != c


# ------------------------------------------------------------------------- every scenario


@pytest.mark.parametrize("name", ONE_GOAL_EACH)
def test_assignment_is_injective_at_every_step(name):
    cfg = scenario_config(name, swap_rate=0.3)  # frequent swaps: many distinct maps per episode
    z = expert_rollout(cfg, 400).assignments  # [B, H, N]
    assert bool(((z >= 0) & (z < cfg.n_goals)).all())
    assert bool(torch.sort(z, dim=-1).values.diff(dim=-1).ne(0).all())
    if name in ("swap", "relay"):
        assert bool(switches(z).any())  # the check saw switching episodes


@pytest.mark.parametrize("name", ONE_GOAL_EACH)
def test_reward_measures_the_goal_acted_on_and_nothing_advances_after_the_last_step(name):
    cfg = scenario_config(name, swap_rate=0.3)
    tr = rollout(NavEnv(cfg, batch_size=300, dtype=torch.float64), PDExpert(), seed=2, noise=0.1)
    held = assigned_goal(tr.goals, tr.assignments)  # [B, H, N, 2] G^t_{z^t}, what step t acted on
    distance = torch.linalg.vector_norm(tr.positions[:, 1:] - held, dim=-1)  # [B, H, N] after the move
    expected = -distance - cfg.collision_penalty * tr.collisions.double()
    if name == "relay":  # plus relay_bonus on entering the radius of the landmark acted on
        inside = distance < cfg.relay_radius  # [B, H, N]
        same_goal = torch.ones_like(inside)
        same_goal[:, 1:] = tr.assignments[:, 1:] == tr.assignments[:, :-1]
        before = torch.zeros_like(inside)
        before[:, 1:] = inside[:, :-1]
        entered = inside & ~(before & same_goal)
        assert bool(entered.any())
        expected = expected + cfg.relay_bonus * entered.double()
    assert torch.allclose(tr.rewards, expected, rtol=0, atol=1e-12)
    assert torch.allclose(tr.final_distance, distance[:, -1], rtol=0, atol=1e-12)
    if name not in ("static", "late"):  # the check saw goals that changed within the episode
        assert not torch.equal(held[:, 1:], held[:, :-1])


def test_dataset_records_goals_and_assignments_per_step_and_the_scenario():
    demos = generate_demonstrations(12, seed=0, env_config=scenario_config("relay", horizon=30))
    assert demos.step_goals().shape == (12, 30, 6, 2) and demos.hidden_assignments.shape == (12, 30, 3)
    # the goal set at the final observation: nothing advances after the last step
    np.testing.assert_array_equal(demos.goals[:, 30], demos.goals[:, 29])
    assert demos.metadata["env"]["scenario"] == "relay"
    moving = generate_demonstrations(4, seed=0, env_config=EnvConfig(scenario="moving"))
    goals = moving.step_goals()
    assert not (goals[:, 1:] == goals[:, :-1]).all(-1).any()  # every landmark moves


# ---------------------------------------------------------------------------------- swap


def test_swap_rate_matches_the_hazard_and_each_switch_is_one_exchange():
    cfg = EnvConfig(scenario="swap")
    b = 4000
    z = expert_rollout(cfg, b).assignments
    changed = switches(z)  # [B, H-1, N]
    fired = changed.any(-1)  # [B, H-1]
    n = fired.numel()  # B (H - 1) Bernoulli(swap_rate) draws, one per step but the last
    rate = cfg.swap_rate
    # 5 binomial standard errors (0.0035 here): a correct process fails this for < 1e-6 of seeds.
    assert abs(float(fired.float().mean()) - rate) < 5 * math.sqrt(rate * (1 - rate) / n)
    assert bool((changed.sum(-1)[fired] == 2).all())  # exactly two agents change ...
    before, after = z[:, :-1][changed].view(-1, 2), z[:, 1:][changed].view(-1, 2)
    assert torch.equal(before.flip(1), after)  # ... and they exchange their landmarks
    pair = changed[fired].int()  # [swaps, N]: which two agents
    share = pair.float().mean(0) * 3 / 2  # each of the 3 pairs uniform: agent i in 2 of 3 pairs
    swaps = pair.shape[0]
    assert torch.allclose(share, torch.ones(3), atol=5 * math.sqrt((2 / 9) / swaps) * 3 / 2)


# -------------------------------------------------------------------------------- moving


def test_moving_landmarks_keep_their_speed_and_stay_in_the_arena():
    cfg = EnvConfig(scenario="moving")
    env = NavEnv(cfg, batch_size=3000, dtype=torch.float64)
    tr = rollout(env, PDExpert(), seed=1)
    v_end = env.dynamics.velocity  # [B, K, 2]
    env.reset(seed=1)
    v_start = env.dynamics.velocity
    speed = torch.linalg.vector_norm(v_start, dim=-1)  # [B, K] units/s
    assert torch.equal(torch.linalg.vector_norm(v_end, dim=-1), speed)  # reflection keeps the speed
    assert bool(((speed >= cfg.speed_min) & (speed <= cfg.speed_max)).all())
    assert abs(float(speed.mean()) - (cfg.speed_min + cfg.speed_max) / 2) < 0.005  # uniform
    g = tr.goals  # [B, H, K, 2]
    assert bool((g.abs() <= cfg.arena).all())
    step = torch.linalg.vector_norm(g[:, 1:] - g[:, :-1], dim=-1)  # [B, H-1, K]
    bounced = (v_end != v_start).any(-1)  # [B, K] landmarks that reflected at least once
    assert bool(bounced.any())
    free = ~bounced[:, None, :].expand_as(step)
    expected = (speed * cfg.dt)[:, None, :].expand_as(step)
    assert torch.allclose(step[free], expected[free], atol=1e-12)
    assert bool((step <= expected + 1e-12).all())


def test_moving_landmark_reflects_at_the_edge():
    env = NavEnv(EnvConfig(scenario="moving"), batch_size=1, dtype=torch.float64)
    lm = [[0.99, 0.0], [0.0, -0.995], [0.0, 0.0]]
    env.reset(seed=0, options={"landmark_pos": lm, "landmark_vel": [[0.4, 0.1], [0.0, -0.1], [0.2, 0.0]]})
    out = env.step(torch.zeros(1, 3, 2, dtype=torch.float64))
    expected = torch.tensor([[0.97, 0.01], [0.0, -0.995], [0.02, 0.0]], dtype=torch.float64)
    assert torch.allclose(out.goals[0], expected, atol=1e-12)  # 0.99 + 0.04 -> mirrored to 0.97
    assert env.dynamics.velocity[0].tolist() == [[-0.4, 0.1], [0.0, 0.1], [0.2, 0.0]]
    with pytest.raises(ValueError, match="use --speed-max below 20"):
        EnvConfig(scenario="moving", speed_max=25.0)
    with pytest.raises(ValueError, match="needs the moving scenario"):
        NavEnv(batch_size=1).reset(options={"landmark_vel": [[0.0, 0.0]] * 3})


# --------------------------------------------------------------------------------- relay


def test_relay_switches_exactly_when_the_agent_reaches_its_landmark():
    cfg = scenario_config("relay")
    env = NavEnv(cfg, batch_size=600)
    tr = rollout(env, PDExpert(), seed=0, noise=0.1)
    z, g, pos = tr.assignments, tr.goals, tr.positions  # [B, H, N], [B, H, K, 2], [B, H+1, N, 2]
    held = assigned_goal(g, z)  # [B, H, N, 2] G^t_{z^t}
    reached = torch.linalg.vector_norm(pos[:, 1:] - held, dim=-1) < cfg.relay_radius  # [B, H, N]
    assert torch.equal(switches(z), reached[:, :-1])  # a switch iff it arrived, never otherwise
    assert int(reached[:, :-1].sum()) > 600 * 3  # (more than one arrival per agent on average)
    # Each agent cycles through its own m = K / N landmarks in order, disjoint from the others'.
    m = cfg.n_goals // cfg.n_agents
    sequence = env.dynamics.owned  # [B, m, N]
    assert bool(torch.sort(sequence.flatten(1), dim=1).values.eq(torch.arange(cfg.n_goals)).all())
    leg = torch.cat([torch.zeros_like(z[:, :1]), switches(z).long().cumsum(1)], dim=1) % m  # [B, H, N]
    assert torch.equal(z, torch.gather(sequence, 1, leg))
    d = torch.cdist(g[:, 0], g[:, 0]) + torch.eye(cfg.n_goals) * 9
    assert float(d.min()) >= cfg.relay_separation


def test_relay_configs_that_cannot_stay_injective_are_refused():
    with pytest.raises(ValueError, match="use --goals 6"):
        EnvConfig(scenario="relay")  # K = N: no second landmark to turn to
    with pytest.raises(ValueError, match="use --goals 8"):
        EnvConfig(scenario="relay", n_agents=4, n_goals=10)  # 10 = 2.5 N: no equal disjoint shares
    with pytest.raises(ValueError, match="--relay-separation 0.27 or less"):
        scenario_config("relay", n_agents=6)
    assert scenario_config("relay", n_agents=4) == EnvConfig(scenario="relay", n_agents=4, n_goals=8,
                                                             horizon=50)


# ------------------------------------------------------------------------------- the expert


@pytest.mark.parametrize("name,floor", [("static", 0.93), ("moving", 0.83), ("swap", 0.88), ("relay", 0.99)])
def test_the_expert_follows_the_goal_it_holds(name, floor):
    cfg = scenario_config(name)
    tr = expert_rollout(cfg, 1000, seed=3)
    z = tr.assignments
    reached = tr.final_distance < cfg.success_radius  # [B, N]
    if name == "swap":  # agents whose goal was the same over the last 15 steps reach it
        reached = reached[(z[:, -15:] == z[:, -1:]).all(1)]
    if name == "relay":  # agents arrive at each of their landmarks
        arrivals = switches(z).sum(1)  # [B, N]
        reached = arrivals >= cfg.n_goals // cfg.n_agents
    assert float(reached.float().mean()) >= floor


# -------------------------------------------------------------------------------- schedules


@pytest.mark.parametrize("name", [n for n in ONE_GOAL_EACH if n != "late"])
def test_a_schedule_retasks_at_the_given_steps(name):
    cfg = scenario_config(name)
    k = cfg.n_goals
    first, second = [k - 1, 0, 1], [0, k - 1, 1]
    tr = expert_rollout(cfg, 200, options={"schedule": [(0, first), (6, second)]})
    z = tr.assignments
    assert bool((z[:, :6] == torch.tensor(first)).all()) and bool((z[:, 6:] == torch.tensor(second)).all())
    # The expert went to its new goal (agents 0 and 1 exchange theirs and must pass each other).
    assert float((tr.final_distance < cfg.success_radius).float().mean()) > 0.75


def test_bad_schedules_are_refused():
    env = NavEnv(batch_size=2)
    cases = [([(3, [0, 1, 2])], "first entry must be at step 0"),
             ([(0, [0, 1, 2]), (0, [1, 0, 2])], "must increase strictly"),
             ([(0, [0, 1, 2]), (25, [1, 0, 2])], "lie in [0, 25)"),
             ([(0, [0, 3, 2])], "goal index in [0, 3)"),
             ([(0, [0, 1])], "expected (3,)"),
             ([(0, [0, 1, 2]), (2.5, [1, 0, 2])], "must be integers"),
             ([], "is empty"),
             ([0, 1], "list of (step, assignment) pairs")]
    for schedule, needle in cases:
        with pytest.raises(ValueError) as e:
            env.reset(options={"schedule": schedule})
        assert needle in str(e.value), (schedule, str(e.value))
    with pytest.raises(ValueError, match="not both"):
        env.reset(options={"schedule": [(0, [0, 1, 2])], "assignment": [0, 1, 2]})


def test_in_relay_visiting_landmarks_beats_hovering_short_of_the_first():
    cfg = scenario_config("relay")
    expert = PDExpert()

    def hover(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        away = goal - obs[..., 2:4]
        return expert(obs, goal - away / torch.linalg.vector_norm(away, dim=-1, keepdim=True).clamp_min(1e-6)
                      * 1.5 * cfg.relay_radius)

    team = {name: float(rollout(NavEnv(cfg, batch_size=300), policy, seed=0).rewards.sum((1, 2)).mean())
            for name, policy in (("expert", expert), ("hover", hover))}
    assert team["expert"] > team["hover"] + 3
    no_bonus = dataclasses.replace(cfg, relay_bonus=0.0)
    plain = {name: float(rollout(NavEnv(no_bonus, batch_size=300), policy, seed=0).rewards.sum((1, 2)).mean())
             for name, policy in (("expert", expert), ("hover", hover))}
    assert plain["hover"] > plain["expert"]  # why the bonus exists: distance alone favours hovering
