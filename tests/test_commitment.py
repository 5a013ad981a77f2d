"""Agents that commit once (lga.methods.commitment, the default where it applies): the commitment
chain against enumeration, the E-step's bound against the exact evidence, its M-step on planted
commitment times, the per-step share where nobody is uncommitted, hindsight goals against the
decoder row by row, and on drifting agents the switch rate that the per-step share alone invents
and the default does not."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from lga.config import ModelConfig, preset_config, scenario_config
from lga.data.generate import generate_demonstrations
from lga.methods import make_method
from lga.methods.base import TrainingData, log_likelihood
from lga.methods.commitment import HINDSIGHT_LAGS, commitment_m_step, commitment_posterior
from lga.methods.off_model import mixture_log_likelihood, self_log_likelihood, uniform_action_log_density
from lga.models import DecoderSpec, GaussianPolicy, Inputs


def brute_force_commitment(e_c: torch.Tensor, e_u: torch.Tensor, first: float, hazard: torch.Tensor):
    """Every commitment time tau in 0..H (H: never) of one chain [H], uncommitted before tau:
    (q(committed) [H], expected commits [H - 1], expected waits [H - 1], log p(a))."""
    h = len(e_c)
    log_w = []
    for tau in range(h + 1):
        if tau == 0:
            prior = 1 - first
        else:
            prior = first * math.prod(1 - float(hazard[s]) for s in range(tau - 1))
            prior *= float(hazard[tau - 1]) if tau < h else 1.0
        log_w.append(math.log(prior) + float(e_u[:tau].sum()) + float(e_c[tau:].sum()))
    log_z = float(np.logaddexp.reduce(log_w))
    p = np.exp(np.array(log_w) - log_z)  # [H + 1]
    committed = np.array([p[: t + 1].sum() for t in range(h)])  # committed at t iff tau <= t
    commits = np.array([p[t + 1] for t in range(h - 1)])  # uncommitted at t, committed at t + 1
    waits = np.array([p[t + 2:].sum() for t in range(h - 1)])  # uncommitted at t and t + 1
    return committed, commits, waits, log_z


def test_the_commitment_chain_is_exact_against_enumeration_of_commitment_times():
    m, h, n = 3, 6, 2
    gen = torch.Generator().manual_seed(0)
    e_c = 3 * torch.randn(m, h, n, generator=gen, dtype=torch.float64)
    e_u = 3 * torch.randn(m, h, n, generator=gen, dtype=torch.float64)
    hazard = torch.tensor([0.1, 0.6, 0.3, 0.9, 0.2], dtype=torch.float64)
    post = commitment_posterior(e_c, e_u, 0.4, hazard)
    commits, waits, first = np.zeros(h - 1), np.zeros(h - 1), 0.0
    for e, i in itertools.product(range(m), range(n)):
        committed, c, w, _ = brute_force_commitment(e_c[e, :, i], e_u[e, :, i], 0.4, hazard)
        np.testing.assert_allclose(post.committed[e, :, i].numpy(), committed, atol=1e-12)
        commits, waits, first = commits + c, waits + w, first + (1 - committed[0]) / (m * n)
    np.testing.assert_allclose(post.commits.numpy(), commits, atol=1e-12)
    np.testing.assert_allclose(post.waits.numpy(), waits, atol=1e-12)
    assert post.first == pytest.approx(first, abs=1e-12)


def test_the_m_step_recovers_planted_commitment_times():
    # 4 000 agents, uncommitted at the first step with probability 0.6, then committing with a
    # hazard per step; emissions that leave no doubt about the state give the empirical shares
    h, agents, first = 6, 4000, 0.6
    hazard = torch.tensor([0.1, 0.5, 0.3, 0.8, 0.4], dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    tau = torch.zeros(agents, dtype=torch.long)  # the commitment time of each agent (h: never)
    late = torch.rand(agents, generator=gen) < first
    for a in torch.nonzero(late).flatten().tolist():
        t = 1
        while t < h and not bool(torch.rand(1, generator=gen) < hazard[t - 1]):
            t += 1
        tau[a] = t
    committed = torch.arange(h)[None, :] >= tau[:, None]  # [agents, H]
    e_c = torch.where(committed, 0.0, -40.0).double().T[None]  # [1, H, agents]
    e_u = torch.where(committed, -40.0, 0.0).double().T[None]
    post = commitment_posterior(e_c, e_u, 0.05, torch.full((h - 1,), 0.5, dtype=torch.float64))
    got_first, got_hazard = commitment_m_step(post)
    # exactly the empirical shares (up to the Beta prior's 1e-3 pseudo-counts) ...
    assert got_first == pytest.approx(float(late.double().mean()), abs=1e-9)
    at_risk = torch.stack([(tau > t).sum() for t in range(h - 1)]).double()
    commit_now = torch.stack([(tau == t + 1).sum() for t in range(h - 1)]).double()
    torch.testing.assert_close(got_hazard, commit_now / at_risk, atol=1e-5, rtol=0)
    # ... and those are the planted ones within sampling error (at least 300 agents at risk)
    assert got_first == pytest.approx(first, abs=0.03)
    torch.testing.assert_close(got_hazard, hazard, atol=0.08, rtol=0)


def _log_path_prior(h: int, n: int, k: int, eps: float, beta: float):
    """Every path of joint maps of one episode of H steps and its log prior under the chain whose
    first map and jump targets follow pi_beta (a jump excludes the current map)."""
    maps = [tuple(m) for m in itertools.product(range(k), repeat=n)]
    log_pi = np.array([-beta * sum(c * (c - 1) / 2 for c in np.bincount(m, minlength=k)) for m in maps])
    log_pi -= np.logaddexp.reduce(log_pi)
    leave = np.log1p(-np.exp(log_pi))
    for path in itertools.product(range(len(maps)), repeat=h):
        value = log_pi[path[0]]
        for t in range(1, h):
            same = path[t] == path[t - 1]
            value += math.log1p(-eps) if same else math.log(eps) + log_pi[path[t]] - leave[path[t - 1]]
        yield [maps[s] for s in path], value


def test_the_commitment_e_step_reports_a_lower_bound_on_the_exact_evidence():
    # one episode of 2 agents, 2 goals and 3 steps: every path of joint maps, and under each path
    # every agent's commitment time, gives log p(a) exactly; the mean field's bound lies below it,
    # and above the bound of the map chain scored under the commitment prior's marginals alone
    demos = generate_demonstrations(1, seed=4, env_config=scenario_config(n_agents=2, n_goals=2, horizon=3))
    data = TrainingData.from_demonstrations(demos)
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(demos), ModelConfig(hidden=16))
    cfg = preset_config("lga")  # the commitment chain: the default on this data
    method = make_method(cfg, demos)
    method.eps, method.beta, method.first_share = 0.2, 1.0, 0.4
    method.hazard = torch.tensor([0.3, 0.6], dtype=torch.float64)
    method.share = torch.tensor([0.2, 0.05, 0.1], dtype=torch.float64)  # committed agents waiting
    _, bound = method.posterior(model, data)
    with torch.no_grad():
        hindsight = self_log_likelihood(model, data, HINDSIGHT_LAGS).double()  # [H, N, J]
        log_u = uniform_action_log_density(model, data)
        log_goal = mixture_log_likelihood(log_likelihood(model, data).double(), log_u, cfg.outlier_rate,
                                          hindsight[..., 0], method.share)[0]  # [H, N, K]
        log_free = torch.logsumexp(hindsight + method.hindsight.log(), -1)  # [H, N]
    prior_committed = 1 - 0.4 * torch.tensor([1.0, 0.7, 0.7 * 0.4], dtype=torch.float64)  # [H]
    exact, under_prior = [], []
    for path, log_prior in _log_path_prior(3, 2, 2, 0.2, 1.0):
        e_c = torch.stack([log_goal[t, range(2), list(z)] for t, z in enumerate(path)])  # [H, N]
        exact.append(log_prior + sum(brute_force_commitment(e_c[:, i], log_free[:, i], 0.4, method.hazard)[3]
                                     for i in range(2)))
        scored = prior_committed[:, None] * e_c + (1 - prior_committed[:, None]) * log_free
        under_prior.append(log_prior + float(scored.sum()))
    log_p, prior_bound = np.logaddexp.reduce(exact), np.logaddexp.reduce(under_prior)
    assert prior_bound < bound <= log_p + 1e-9


def test_with_no_agent_uncommitted_the_commitment_chain_is_the_per_step_share():
    # a committed agent's step is scored as the default's (goal, off-model and waiting shares), so
    # with nobody uncommitted the commitment chain gives the default's lambda and M-steps
    demos = generate_demonstrations(3, seed=5, env_config=scenario_config("late", horizon=10))
    data = TrainingData.from_demonstrations(demos)
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(demos), ModelConfig(hidden=16))
    committing, per_step = (make_method(preset_config("lga", commitment=c), demos) for c in (True, False))
    for method in (committing, per_step):
        method.eps, method.beta = 0.1, 2.0
        method.share = torch.linspace(0.05, 0.3, 10, dtype=torch.float64)
    committing.first_share = 1e-12
    got, want = committing.assign(model, data, 1), per_step.assign(model, data, 1)
    torch.testing.assert_close(got.weights, want.weights, rtol=0, atol=1e-6)
    torch.testing.assert_close(committing.share, per_step.share, rtol=0, atol=1e-9)
    assert (committing.eps, committing.beta) == pytest.approx((per_step.eps, per_step.beta), rel=1e-6)
    assert not torch.allclose(committing.share, torch.linspace(0.05, 0.3, 10, dtype=torch.float64))


def test_hindsight_goals_score_each_agent_heading_for_its_own_later_position():
    demos = generate_demonstrations(2, seed=3, env_config=scenario_config("late", horizon=10))
    data = TrainingData.from_demonstrations(demos)
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(demos), ModelConfig(hidden=16))
    lags = (0, 3, 20)
    got = self_log_likelihood(model, data, lags)  # [T, N, 3]
    assert got is not None and got.shape == (*data.shape[:2], 3)
    pos = data.positions.view(2, 10, -1, 2)
    for j, lag in enumerate(lags):
        later = pos[:, [min(t + lag, 9) for t in range(10)]].reshape_as(data.positions)  # clamped at the end
        x = Inputs(data.obs, None, data.goal_input(later, data.positions))
        want = model.log_prob(x, data.actions).detach()
        torch.testing.assert_close(got[..., j], want, rtol=0, atol=1e-5)
    assert not torch.allclose(got[..., 0], got[..., 1])  # the lags are not one goal
    # a ragged episode (the second ends after 6 steps): its later positions stop at its last real
    # step, never in the padding
    mask = torch.tensor([True] * 10 + [True] * 6 + [False] * 4)
    ragged = dataclasses.replace(data, mask=mask)
    got = self_log_likelihood(model, ragged, (3,))[..., 0]  # [T, N]
    later = torch.cat([pos[e, [min(t + 3, last) for t in range(10)]] for e, last in ((0, 9), (1, 5))])
    x = Inputs(data.obs, None, data.goal_input(later, data.positions))
    want = model.log_prob(x, data.actions).detach() * mask[:, None]
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


def _drifting(episodes: int, seed: int):
    """Agents that drift 6 steps, each toward a random point within 0.3 of it, then head for their
    landmark (the label of the drift steps: that landmark)."""
    return generate_demonstrations(episodes, seed=seed, env_config=scenario_config("late", drift_radius=0.3))


def test_drifting_agents_need_no_switch_by_default_and_the_per_step_share_alone_invents_them():
    from lga.evaluation import label_monitor
    from lga.trainer import train

    demos = _drifting(150, seed=8)
    tiny = dict(iterations=12, max_iterations=None, steps_per_iteration=200, batch_size=256,
                model=ModelConfig(hidden=64))
    runs = {c: train(demos, preset_config("lga", commitment=c, **tiny), monitor=label_monitor(demos))
            for c in (False, True)}
    last = {c: r.metrics[-1] for c, r in runs.items()}  # the last E-step's row: the eps it used, its labels
    assert last[True]["switch_rate"] < 1e-3 < last[False]["switch_rate"] / 2
    assert last[True]["acc_step"] > max(0.97, last[False]["acc_step"])
    assert 0.15 < last[True]["uncommitted"] < 0.35  # 6 steps of 25 drift: 0.24


def test_the_commitment_chain_runs_where_it_applies_and_the_per_step_share_elsewhere():
    demos = generate_demonstrations(2, seed=0, env_config=scenario_config("late", horizon=8))
    assert make_method(preset_config("lga"), demos).committing  # the default
    blind = dataclasses.replace(demos.unlabeled(), positions=None)  # hindsight goals need positions
    assert not make_method(preset_config("lga"), blind).committing
    for preset in ("one-goal", "episode", "step", "paper"):
        assert not make_method(preset_config("lga", preset), demos).committing
    assert not make_method(preset_config("lga", commitment=False), demos).committing
    assert not make_method(preset_config("lga", posterior="step"), demos).committing
