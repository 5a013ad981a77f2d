"""Many agents: the decoder's split first layer, candidate pruning (no labels; exact with C = K),
the chain with one reset for long episodes, and the scaled arena on the command line."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from lga.cli.grid_verbs import grid_configs
from lga.cli.main import build_parser, main
from lga.config import EnvConfig, ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.env.arenas import scaled_arena, scaled_env_config
from lga.env.policy_inputs import all_goal_inputs
from lga.m_step import fixed_updates
from lga.methods import chain, segments
from lga.methods.base import TrainingData, log_likelihood, uniform_weights
from lga.methods.candidates import coverage, nearest_goals
from lga.models import GaussianPolicy
from lga.trainer import most_em_steps, train


def weights_bytes(model: torch.nn.Module) -> bytes:
    return b"".join(p.detach().numpy().tobytes() for p in model.state_dict().values())


@pytest.fixture(scope="module")
def many() -> Demonstrations:
    """A small many-agent dataset with more goals than agents, in the scaled arena."""
    return generate_demonstrations(12, seed=3, env_config=scaled_env_config(6, n_goals=9))


# --- the split first layer --------------------------------------------------------------------------

@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_split_first_layer_scores_equal_the_concatenated_forward(covariance):
    torch.manual_seed(0)
    n, k, d = 5, 7, 4 + 2 * 4
    model = GaussianPolicy(d + 2, ModelConfig(hidden=32, covariance=covariance)).double()
    obs = torch.randn(6, n, d, dtype=torch.float64) * 3  # positions far from the origin too
    goals = torch.randn(6, k, 2, dtype=torch.float64) * 3
    actions = torch.randn(6, n, 2, dtype=torch.float64)
    x = all_goal_inputs(obs, goals)  # [S, N, K, D+2]
    reference = model.log_prob(x, actions[:, :, None].expand(6, n, k, 2))
    pos = obs[..., 2:4]
    assert torch.allclose(model.score_goals(obs, None, goals, pos, actions), reference, rtol=0, atol=1e-10)
    picked = torch.stack([torch.randperm(k)[:3] for _ in range(6 * n)]).view(6, n, 3)
    assert torch.allclose(model.score_goals(obs, None, goals, pos, actions, picked),
                          reference.gather(-1, picked), rtol=0, atol=1e-10)


def test_decoder_is_a_plain_mlp_whose_old_state_dict_loads_and_gives_the_same_function():
    torch.manual_seed(1)
    cfg = ModelConfig(hidden=16, layers=2)
    plain = nn.Sequential(nn.Linear(10, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 4))
    model = GaussianPolicy(10, cfg)
    model.load_state_dict({f"net.{key}": value for key, value in plain.state_dict().items()})
    x, a = torch.randn(9, 10), torch.randn(9, 2)
    out = plain(x)
    std = nn.functional.softplus(out[:, 2:]) + cfg.min_std
    expected = torch.distributions.Normal(out[:, :2], std).log_prob(a).sum(-1)
    assert torch.equal(model.mean_action(x), out[:, :2])
    assert torch.equal(model.log_prob(x, a), expected)  # the same bits as torch.distributions


# --- candidate pruning ------------------------------------------------------------------------------

def test_candidates_read_no_labels(many):
    shuffled = dataclasses.replace(many, hidden_assignments=np.roll(many.hidden_assignments, 1, axis=-1))
    unlabelled = Demonstrations.from_arrays(many.observations, many.actions, many.goals,
                                            positions=many.positions)
    picked = [TrainingData.from_demonstrations(d, candidates=3).candidates
              for d in (many, shuffled, unlabelled)]
    assert picked[0].shape == (12, 6, 3)
    assert torch.equal(picked[0], picked[1]) and torch.equal(picked[0], picked[2])
    cfg = preset_config("lga", iterations=2, max_iterations=2, steps_per_iteration=20, candidates=3,
                        model=ModelConfig(hidden=16))
    a, b = train(many, cfg), train(shuffled, cfg)
    assert weights_bytes(a.model) == weights_bytes(b.model)


def test_candidates_are_the_goals_each_agent_comes_nearest_to():
    # One episode of 2 steps, 2 agents, 3 goals: agent 0 passes goal 2 then stops at goal 0;
    # agent 1 stays nearer goal 2 than goal 1.
    obs = torch.zeros(2, 2, 6)
    obs[0, 0, 2:4] = torch.tensor([2.0, 2.0])
    obs[1, 0, 2:4] = torch.tensor([0.0, 0.1])
    obs[:, 1, 2:4] = torch.tensor([5.0, 5.0])
    goals = torch.tensor([[0.0, 0.0], [9.0, 9.0], [2.0, 2.1]]).expand(2, 3, 2)
    assert nearest_goals(obs[..., 2:4], goals, horizon=2, count=2).tolist() == [[[2, 0], [2, 1]]]


def test_pruned_log_likelihood_scores_the_candidates_and_floors_the_rest(many):
    torch.manual_seed(2)
    full = TrainingData.from_demonstrations(many)
    pruned = TrainingData.from_demonstrations(many, candidates=3)
    model = GaussianPolicy(full.in_dim, ModelConfig(hidden=16))
    exact, approx = log_likelihood(model, full), log_likelihood(model, pruned)  # [T, N, K]
    cand = pruned.step_candidates(0, full.shape[0])  # [T, N, 3]
    assert torch.allclose(approx.gather(-1, cand), exact.gather(-1, cand), atol=1e-5)
    floor = exact.gather(-1, cand).amin(-1, keepdim=True)
    left_out = torch.ones_like(exact, dtype=torch.bool).scatter_(-1, cand, False)
    assert torch.allclose(approx[left_out], floor.expand_as(exact)[left_out], atol=1e-5)
    w = uniform_weights(pruned)
    assert torch.allclose(w.sum(-1), torch.ones(w.shape[:2]))
    assert torch.equal(w > 0, ~left_out)


def test_all_goals_as_candidates_is_exactly_no_pruning(many):
    assert TrainingData.from_demonstrations(many, candidates=9).candidates is None
    small = dict(iterations=2, max_iterations=2, steps_per_iteration=20, model=ModelConfig(hidden=16))
    a = train(many, preset_config("lga", candidates=9, **small))
    b = train(many, preset_config("lga", candidates=None, **small))
    assert weights_bytes(a.model) == weights_bytes(b.model)


def test_coverage_counts_agent_steps_whose_goal_is_a_candidate():
    cand = torch.tensor([[[0, 1], [2, 0]]])  # [M=1, N=2, C=2]
    z = torch.tensor([[[1, 2], [1, 1]]])  # [M=1, H=2, N=2]
    assert coverage(cand, z) == 0.75


# --- the chain with at most one reset -----------------------------------------------------------

def brute_force_one_reset(log_lik: torch.Tensor, eps: float) -> tuple[torch.Tensor, float, float]:
    """Enumerate every path with at most one reset (reset form of the chain) for one episode."""
    h, n, k = log_lik.shape
    maps = list(itertools.permutations(range(k), n))
    p = len(maps)
    rho = eps * p / (p - 1)
    lam = torch.zeros_like(log_lik)
    total, switches = 0.0, 0.0
    for reset in [None, *range(1, h)]:
        for first, second in itertools.product(maps, maps if reset is not None else [None]):
            path = [first if reset is None or t < reset else second for t in range(h)]
            log_w = -math.log(p) + sum(float(log_lik[t, i, path[t][i]]) for t in range(h) for i in range(n))
            if reset is None:
                log_w += (h - 1) * math.log1p(-rho)
            else:
                log_w += (h - 2) * math.log1p(-rho) + math.log(rho) - math.log(p)
            w = math.exp(log_w)
            total += w
            switches += w * (reset is not None and first != second)
            for t in range(h):
                for i in range(n):
                    lam[t, i, path[t][i]] += w
    return lam / total, math.log(total), switches / total


def test_one_reset_chain_is_the_chain_restricted_to_one_reset():
    torch.manual_seed(3)
    log_lik = torch.randn(3, 4, 2, 3, dtype=torch.float64)  # [M, H, N, K]
    lam, log_evidence, switches = segments.one_reset_chain_posterior(log_lik, 0.2, exact_segments=True)
    for e in range(3):
        ref_lam, ref_ev, ref_sw = brute_force_one_reset(log_lik[e], 0.2)
        assert torch.allclose(lam[e], ref_lam, atol=1e-12)
        assert abs(float(log_evidence[e]) - ref_ev) < 1e-10 and abs(float(switches[e]) - ref_sw) < 1e-10


def test_one_reset_chain_with_two_steps_is_the_exact_chain():
    torch.manual_seed(4)
    log_lik = torch.randn(5, 2, 3, 4, dtype=torch.float64) * 2
    for ours, exact in zip(segments.one_reset_chain_posterior(log_lik, 0.1, exact_segments=True),
                           chain.exact_chain_posterior(log_lik, 0.1), strict=True):
        assert torch.allclose(ours, exact, atol=1e-12)


def test_one_reset_route_with_sinkhorn_recovers_a_planted_switch():
    torch.manual_seed(5)
    m, h, n = 4, 30, 9
    first, second = torch.randperm(n), torch.randperm(n)
    truth = torch.stack([first if t < 17 else second for t in range(h)])  # [H, N]
    log_lik = torch.randn(m, h, n, n, dtype=torch.float64)
    bonus = torch.full((m, h, n, 1), 3.0, dtype=torch.float64)
    log_lik.scatter_add_(3, truth.expand(m, h, n)[..., None], bonus)
    assert chain.chain_route(h, n, n, max_segment_entries=0) == "one-reset"
    post = chain.chain_posterior(log_lik, 0.01, max_segment_entries=0)
    assert torch.allclose(post.lam.sum(-1), torch.ones(m, h, n, dtype=torch.float64), atol=1e-8)
    assert (post.lam.argmax(-1) == truth).double().mean() > 0.99
    assert 0.9 * m < post.expected_switches < 1.1 * m  # one switch per episode


def test_chain_routes():
    assert chain.chain_route(25, 3, 3) == "exact"
    assert chain.chain_route(25, 8, 8) == "segment"
    assert chain.chain_route(103, 50, 50) == "one-reset"


# --- the scaled arena from the command line --------------------------------------------------------

def test_generate_with_scaled_arena_stores_explicit_numbers(tmp_path):
    out = tmp_path / "d.npz"
    assert main(["generate", "--episodes", "3", "--agents", "10", "--goals", "12", "--scaled-arena",
                 "--out", str(out), "--quiet"]) == 0
    env = Demonstrations.load(out).metadata["env"]
    assert env["arena"] == pytest.approx(math.sqrt(10 / 3)) and env["horizon"] == 46
    assert EnvConfig(**env) == scaled_env_config(10, n_goals=12)  # a round trip does not scale again
    assert main(["generate", "--episodes", "2", "--agents", "10", "--goals", "10", "--scaled-arena",
                 "--horizon", "30", "--out", str(tmp_path / "e.npz"), "--quiet"]) == 0
    assert Demonstrations.load(tmp_path / "e.npz").metadata["env"]["horizon"] == 30  # given wins


def test_reproduce_grid_env_holds_the_scaled_numbers():
    args = build_parser().parse_args(["reproduce", "--out", "x", "--agents", "20", "--goals", "20",
                                      "--scaled-arena", "--methods", "lga", "--demos", "5"])
    grid = grid_configs(args)[0]
    assert grid.env == {"n_agents": 20, "n_goals": 20, **scaled_arena(20)}
    assert grid.env_config("static") == scaled_env_config(20)
    assert json.loads(json.dumps(grid.env)) == grid.env  # plain numbers


def test_more_goals_than_agents_train_and_evaluate_end_to_end(tmp_path):
    data, run = tmp_path / "d.npz", tmp_path / "run"
    assert main(["generate", "--episodes", "6", "--agents", "4", "--goals", "6", "--scaled-arena",
                 "--out", str(data), "--quiet"]) == 0
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), "--quiet",
                 "--iterations", "2", "--max-iterations", "2", "--steps-per-iteration", "5",
                 "--hidden", "8", "--candidates", "3"]) == 0
    assert main(["evaluate", str(run), "--episodes", "3"]) == 0


def test_up_to_eight_goals_every_goal_is_scored_beyond_it_the_nearest_c(many):
    cfg = preset_config("lga")
    assert (cfg.candidate_count(8), cfg.candidate_count(9), cfg.candidates) == (None, 4, 4)
    small = dict(iterations=2, max_iterations=2, steps_per_iteration=20, model=ModelConfig(hidden=16))
    exact = train(many, preset_config("lga", candidates=9, **small))  # all 9 of K = 9
    pruned = train(many, preset_config("lga", **small))  # K = 9 > 8: the 4 nearest
    unpruned = train(many, preset_config("lga", candidates=None, **small))
    assert weights_bytes(exact.model) == weights_bytes(unpruned.model) != weights_bytes(pruned.model)


def test_m_step_balance_lengthens_m_steps_to_a_share_of_the_e_steps_rows(many):
    data = TrainingData.from_demonstrations(many, candidates=4)
    t, n, _ = data.shape
    cfg = preset_config("lga", steps_per_iteration=1, batch_size=8, step_epochs=None)
    assert cfg.m_step_balance == 0.125  # the default preset's
    assert fixed_updates(cfg, data) == math.ceil(0.125 * t * n * 4 / 8)
    assert fixed_updates(dataclasses.replace(cfg, m_step_balance=None), data) == 1
    capped = dataclasses.replace(cfg, step_epochs=0.25)  # the little-data cap wins
    assert fixed_updates(capped, data) == math.ceil(0.25 * t * n / 8)
    # the paper's largest grid cell (N = K = 3, 3 500 demonstrations of 25 steps) keeps 200 updates
    paper = SimpleNamespace(shape=(3500 * 25, 3, 3), candidates=None)
    assert fixed_updates(preset_config("lga"), paper) == 200  # type: ignore[arg-type]
    more = SimpleNamespace(shape=(4000 * 25, 3, 3), candidates=None)
    assert fixed_updates(preset_config("lga"), more) > 200  # type: ignore[arg-type]


def test_longer_m_steps_spend_the_same_update_budget_in_fewer_em_steps(many):
    data = TrainingData.from_demonstrations(many, candidates=4)
    cfg = preset_config("lga", iterations=2, max_iterations=30, steps_per_iteration=10, batch_size=64,
                        model=ModelConfig(hidden=16))
    updates = fixed_updates(cfg, data)  # 0.125 T N 4 / 64 > 10
    assert updates > 10 and most_em_steps(cfg, data) == max(2, math.ceil(30 * 10 / updates)) < 30
    assert most_em_steps(dataclasses.replace(cfg, m_step_balance=None), data) == 30
    result = train(many, cfg)
    em = [r for r in result.metrics if not r.get("final_fit")]
    assert len(em) == most_em_steps(cfg, data) and len(result.metrics) == len(em) + 1
    assert all(r["m_steps"] == updates for r in em)
