"""Goals that agents share, in the env (lga.env.scenarios gather / handoff / late, the expert's
ring around a shared landmark, evaluation's success on shared landmarks)."""

from __future__ import annotations

import math

import pytest
import torch

from lga.config import EnvConfig, scenario_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv, assigned_goal
from lga.env.rollout import rollout
from lga.env.scenarios import crowd_radius
from lga.evaluation import episode_scores


def expert_rollout(config: EnvConfig, episodes: int, seed: int = 0, noise: float = 0.1):
    return rollout(NavEnv(config, batch_size=episodes), PDExpert(), seed=seed, noise=noise)


def shared(z: torch.Tensor, k: int) -> torch.Tensor:
    """Whether each agent shares its goal at each step [B, H, N], from z [B, H, N]."""
    counts = torch.nn.functional.one_hot(z, k).sum(-2, keepdim=True)  # [B, H, 1, K]
    return counts.expand(*z.shape, k).gather(-1, z[..., None])[..., 0] > 1


def test_gather_keeps_the_static_scene_and_shares_landmarks_as_drawn():
    balanced = scenario_config("gather", gather_mix=0.0)
    assert (balanced.n_agents, balanced.n_goals) == (6, 2)
    static = NavEnv(EnvConfig(n_agents=6, n_goals=2), batch_size=3000)
    env = NavEnv(balanced, batch_size=3000)
    env.reset(seed=5)
    static.reset(seed=5)
    assert torch.equal(env.state.pos, static.state.pos) and torch.equal(env.state.goals, static.state.goals)
    assert torch.equal(env.state.assignment, static.state.assignment)  # mix 0: the balanced map
    free = NavEnv(scenario_config("gather", gather_mix=1.0), batch_size=3000)
    free.reset(seed=5)
    counts = torch.nn.functional.one_hot(free.state.assignment, 2).sum(1)[:, 0]  # agents on goal 0
    binomial = torch.tensor([math.comb(6, c) / 64 for c in range(7)], dtype=torch.float64)
    observed = torch.bincount(counts, minlength=7).double() / 3000
    assert (observed - binomial).abs().max() < 0.03  # mix 1: independent uniform draws
    z = expert_rollout(balanced, 20).assignments
    assert torch.equal(z, z[:, :1].expand_as(z))  # static goals


def test_handoff_turns_on_arrival_to_another_landmark_and_shares_a_quarter_of_the_steps():
    cfg = scenario_config("handoff")
    assert (cfg.n_goals, cfg.horizon) == (cfg.n_agents + 1, 50)
    tr = expert_rollout(cfg, 600, seed=1)
    z = tr.assignments  # [B, H, N]
    assert float(shared(z, cfg.n_goals).any(-1).double().mean()) >= 0.25
    turned = z[:, 1:] != z[:, :-1]  # [B, H - 1, N]
    held = assigned_goal(tr.goals[:, :-1], z[:, :-1])  # [B, H - 1, N, 2]
    distance = torch.linalg.vector_norm(tr.positions[:, 1:-1] - held, dim=-1)
    crowd = crowd_radius(z[:, :-1].flatten(0, 1), cfg.n_goals, cfg.agent_radius).view_as(distance)
    reach = cfg.relay_radius + crowd
    assert bool(turned.any())
    assert bool((distance[turned] < reach[turned].to(distance.dtype)).all())  # only on arrival ...
    assert bool((distance[~turned] >= reach[~turned].to(distance.dtype)).all())  # ... and always then
    # with handoff_rate 1 an arriving agent joins another's landmark whenever one is held
    always = expert_rollout(scenario_config("handoff", handoff_rate=1.0), 300, seed=1).assignments
    never = expert_rollout(scenario_config("handoff", handoff_rate=0.0), 300, seed=1).assignments
    assert shared(always, cfg.n_goals).double().mean() > shared(never, cfg.n_goals).double().mean() + 0.2


def test_late_agents_act_on_their_own_point_first_and_keep_their_label():
    cfg = scenario_config("late", drift_radius=0.0, horizon=12, commit_delay=5)
    env = NavEnv(cfg, batch_size=50, dtype=torch.float64)
    tr = rollout(env, PDExpert(), seed=2)
    start = tr.positions[:, 0]  # [B, N, 2]: drift_radius 0 is waiting where it started
    expert = PDExpert()
    for t in range(cfg.horizon):
        goal = start if t < cfg.commit_delay else assigned_goal(tr.goals[:, t], tr.assignments[:, t])
        assert torch.allclose(tr.actions[:, t], expert(tr.observations[:, t], goal), atol=1e-12)
    assert torch.equal(tr.assignments, tr.assignments[:, :1].expand_as(tr.assignments))
    moved = torch.linalg.vector_norm(tr.positions[:, cfg.commit_delay] - start, dim=-1)
    assert float(moved.median()) < 0.01  # it waited (unless a neighbour's repulsion pushed it)
    drifting = expert_rollout(scenario_config("late", drift_radius=0.3, horizon=12), 200).positions
    away = torch.linalg.vector_norm(drifting[:, 6] - drifting[:, 0], dim=-1)
    assert 0.05 < float(away.mean()) < 0.3  # it drifted, not far


def test_agents_sharing_a_landmark_settle_on_a_ring_without_orbiting():
    cfg = scenario_config("gather", gather_mix=0.0, n_goals=3, horizon=80)  # two agents per landmark
    tr = expert_rollout(cfg, 200, noise=0.0)
    goal = assigned_goal(tr.goals, tr.assignments)  # [B, H, N, 2]
    offset = tr.positions[:, 1:] - goal
    ring = PDExpert().config.share_spacing / (2 * math.sin(math.pi / 2))
    distance = torch.linalg.vector_norm(offset[:, -1], dim=-1)
    assert float((distance - ring).abs().median()) < 0.02  # on the ring ...
    angle = torch.atan2(offset[..., 1], offset[..., 0])
    turn = torch.remainder(angle[:, -1] - angle[:, -11] + math.pi, 2 * math.pi) - math.pi
    assert float(turn.abs().median()) < 0.05  # ... and still there (no orbit in the last 10 steps)
    assert float(tr.collisions[:, -10:].double().mean()) < 0.05
    scores = episode_scores(tr, cfg.success_radius, cfg.agent_radius, cfg.n_goals)
    assert float(scores["success"].mean()) > 0.9  # within reach of a shared landmark
    assert float(episode_scores(tr, cfg.success_radius)["success"].mean()) < 0.1  # not of its centre


def test_one_goal_each_expert_and_scenarios_are_unchanged_by_sharing():
    # the ring applies only where goals are equal: one agent per landmark is the plain controller
    obs = torch.randn(7, 3, 8, dtype=torch.float64)
    goal = torch.randn(7, 3, 2, dtype=torch.float64)
    expert = PDExpert()
    assert torch.equal(expert._ring_point(goal, obs[..., 2:4]), goal)
    static = generate_demonstrations(20, seed=3).arrays()
    at_once = EnvConfig(scenario="late", commit_delay=0)
    no_late = generate_demonstrations(20, seed=3, env_config=at_once).arrays()
    for key in ("observations", "actions", "goals", "assignments"):
        assert (static[key] == no_late[key]).all(), key  # committing at once is the static task


@pytest.mark.parametrize("name", ["gather", "handoff", "late"])
def test_new_scenarios_are_recorded_in_the_dataset(name):
    demos = generate_demonstrations(4, seed=0, env_config=scenario_config(name, horizon=10))
    assert demos.metadata["env"]["scenario"] == name
    assert demos.hidden_assignments.shape == (4, 10, demos.n_agents)


def test_lga_learns_who_shares_which_landmark_where_bc_cannot():
    # 4 agents on 2 landmarks, 60 short episodes, a small decoder: lga's posterior finds who went
    # where (bc's balanced random labels are right about half the time), and its policy scores
    # above bc's in the run's own scenario.
    from lga.config import ModelConfig, preset_config
    from lga.evaluation import evaluate, label_monitor
    from lga.trainer import train

    cfg = scenario_config("gather", n_agents=4, n_goals=2, horizon=12)
    demos = generate_demonstrations(60, seed=4, env_config=cfg)
    tiny = dict(iterations=6, max_iterations=None, steps_per_iteration=60, batch_size=256,
                model=ModelConfig(hidden=32))
    runs = {m: train(demos, preset_config(m, **tiny), monitor=label_monitor(demos)) for m in ("lga", "bc")}
    acc = {m: r.metrics[-1]["acc_step"] for m, r in runs.items()}
    assert acc["lga"] > 0.9 and acc["bc"] < 0.65
    reward = {m: evaluate(r.model, cfg, episodes=40, seed=1)["normalised_reward"] for m, r in runs.items()}
    assert reward["lga"] > reward["bc"] + 0.1


def test_infer_reports_the_calibration_and_draws_the_reliability_diagram(tmp_path, capsys):
    import json

    import numpy as np

    from lga.cli.main import main
    from lga.evaluation import reliability

    data, run = tmp_path / "d.npz", tmp_path / "run"
    assert main(["generate", "--episodes", "8", "--horizon", "6", "--out", str(data), "--quiet"]) == 0
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), "--iterations", "1",
                 "--max-iterations", "none", "--steps-per-iteration", "5", "--hidden", "8", "--quiet"]) == 0
    capsys.readouterr()
    figs = tmp_path / "figs"
    assert main(["infer", str(run), "--data", str(data), "--out", str(tmp_path / "l.npz"),
                 "--plot", str(figs), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    lam = np.load(tmp_path / "l.npz")["posterior"]
    labels = generate_demonstrations(8, seed=0, env_config=EnvConfig(horizon=6)).hidden_assignments
    assert report["ece"] == pytest.approx(reliability(lam, labels).ece)
    assert report["ece"] == pytest.approx(1 - report["acc_step"])  # bc's one-hot labels: confidence 1
    assert sorted(p.name for p in figs.iterdir()) == ["fig_reliability.pdf", "fig_reliability.png"]
    # lga plot RUN --data D: the learning curves and the same diagram
    plots = tmp_path / "plots"
    assert main(["plot", str(run), "--data", str(data), "--out", str(plots)]) == 0
    assert sorted(p.name for p in plots.iterdir()) == ["fig_reliability.pdf", "fig_reliability.png",
                                                       "learning_curves.pdf", "learning_curves.png"]
    unlabelled = tmp_path / "u.npz"
    Demonstrations.load(data).unlabeled().save(unlabelled)
    assert main(["plot", str(run), "--data", str(unlabelled), "--out", str(tmp_path / "p2")]) == 2
    assert "needs the hidden labels" in capsys.readouterr().err


def test_on_a_late_start_lga_labels_the_waiting_steps_and_its_agents_set_off_at_once():
    # Agents wait 6 steps before heading to their landmarks. lga's commitment chain carries each
    # agent's goal over the wait (the standing steps are uncommitted), and its final fit trains
    # the acting policy on the committed rows alone (lambda times q(c)): handed its landmark at
    # rest, an agent sets off as the committed expert does. Fitted to lambda alone, the policy
    # averaged "stay" (the waiting rows) and "go" at rest, a first step a sixth of the expert's.
    from lga.config import ModelConfig, preset_config
    from lga.evaluation import evaluate, label_monitor
    from lga.trainer import train

    cfg = scenario_config("late")
    demos = generate_demonstrations(150, seed=8, env_config=cfg)
    tiny = dict(iterations=8, max_iterations=None, steps_per_iteration=150, batch_size=256,
                model=ModelConfig(hidden=64))
    runs = {m: train(demos, preset_config(m, **tiny), monitor=label_monitor(demos)) for m in ("lga", "bc")}
    assert runs["lga"].metrics[-1]["acc_step"] > 0.95
    reward = {m: evaluate(r.model, cfg, episodes=60, seed=1)["normalised_reward"] for m, r in runs.items()}
    assert reward["lga"] > reward["bc"] + 0.1
    env = NavEnv(cfg, batch_size=60)
    obs, goals = env.reset(seed=1)  # every agent at rest
    goal = assigned_goal(goals, env.state.assignment)  # [B, N, 2]
    first, expert = runs["lga"].model.act(obs, goal), PDExpert()(obs, goal)  # [B, N, 2]
    assert float(first.norm(dim=-1).mean() / expert.norm(dim=-1).mean()) > 0.5
    assert float(torch.nn.functional.cosine_similarity(first, expert, dim=-1).mean()) > 0.9
