"""The E-step of LGA (eq. 7) and the hard-EM assignment on planted log-likelihoods."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lga.methods.hard_em import hard_assignment
from lga.methods.lga import assignment_posterior, e_step, independent_posterior, sinkhorn_posterior

UNIFORM3 = torch.full((3,), -math.log(3))


def brute_force_marginals(score: torch.Tensor) -> torch.Tensor:
    """Marginals over injective maps by explicit enumeration, one batch element [N, K]."""
    n, k = score.shape
    lam = torch.zeros(n, k, dtype=torch.float64)
    total = 0.0
    for sigma in itertools.permutations(range(k), n):
        w = math.exp(sum(float(score[i, sigma[i]]) for i in range(n)))
        total += w
        for i in range(n):
            lam[i, sigma[i]] += w
    return lam / total


def test_per_step_e_step_is_bayes_rule_on_planted_likelihoods():
    log_lik = torch.log(torch.tensor([[[0.7, 0.2, 0.1]], [[0.1, 0.1, 0.8]]]))  # [T=2, N=1, K=3]
    theta = torch.log(torch.tensor([0.5, 0.25, 0.25]))
    lam, log_evidence = e_step(log_lik, theta, horizon=1, posterior="step", one_goal_per_agent=False)
    expected = torch.tensor([[0.35, 0.05, 0.025], [0.05, 0.025, 0.2]])
    assert torch.allclose(lam[:, 0], expected / expected.sum(1, keepdim=True), atol=1e-6)
    assert math.isclose(log_evidence, math.log(0.425) + math.log(0.275), rel_tol=1e-5)


def test_episode_tied_posterior_multiplies_step_likelihoods():
    # Two steps of one episode: weak evidence each for goal 1; together stronger than either.
    step = torch.log(torch.tensor([[0.3, 0.4, 0.3]]))  # [N=1, K=3]
    log_lik = torch.stack([step, step])  # [T=2, 1, 3]
    lam, _ = e_step(log_lik, UNIFORM3, horizon=2, posterior="episode", one_goal_per_agent=False)
    p = torch.tensor([0.09, 0.16, 0.09])
    assert torch.allclose(lam[0, 0], p / p.sum(), atol=1e-6) and torch.equal(lam[0], lam[1])


def test_exact_assignment_posterior_matches_enumeration_and_k_greater_than_n():
    gen = torch.Generator().manual_seed(0)
    for n, k in [(3, 3), (2, 4), (3, 5)]:
        score = torch.randn(4, n, k, generator=gen, dtype=torch.float64) * 2
        lam, _ = assignment_posterior(score)
        for b in range(4):
            assert torch.allclose(lam[b], brute_force_marginals(score[b]), atol=1e-10)
        assert torch.allclose(lam.sum(-1), torch.ones(4, n, dtype=torch.float64))
        assert (lam.sum(1) <= 1 + 1e-9).all()  # a goal is taken by at most one agent


def test_one_goal_per_agent_resolves_a_conflict_the_mean_field_cannot():
    # Both agents prefer goal 0, agent 0 much more strongly: only the constrained posterior
    # sends agent 1 to goal 1.
    score = torch.log(torch.tensor([[[0.98, 0.01, 0.01], [0.6, 0.39, 0.01]]]))
    free, _ = independent_posterior(score)
    constrained, _ = assignment_posterior(score)
    assert free[0, 1].argmax() == 0 and constrained[0, 1].argmax() == 1


def test_sinkhorn_marginals_for_large_n_are_doubly_stochastic_and_agree_when_peaked():
    gen = torch.Generator().manual_seed(1)
    perm = torch.randperm(12, generator=gen)
    score = torch.randn(2, 12, 12, generator=gen, dtype=torch.float64)
    score[:, torch.arange(12), perm] += 8.0  # a clear planted assignment
    lam, _ = sinkhorn_posterior(score)
    assert torch.allclose(lam.sum(-1), torch.ones(2, 12, dtype=torch.float64), atol=1e-8)
    assert torch.allclose(lam.sum(1), torch.ones(2, 12, dtype=torch.float64), atol=1e-2)
    assert torch.equal(lam.argmax(-1), perm.expand(2, 12))
    lam_big, _ = assignment_posterior(score)  # 12 agents: dispatched to Sinkhorn
    assert torch.allclose(lam_big, lam)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["step", "episode"]), st.booleans(),
       st.floats(1.0, 1e4))
def test_rows_sum_to_one_goal_permutation_permutes_lambda_and_no_nan(seed, posterior, constrained, scale):
    gen = torch.Generator().manual_seed(seed)
    log_lik = torch.randn(10, 3, 3, generator=gen) * scale  # extreme log-likelihoods included
    lam, log_evidence = e_step(log_lik, UNIFORM3, horizon=5, posterior=posterior,
                               one_goal_per_agent=constrained)
    assert torch.isfinite(lam).all() and math.isfinite(log_evidence)
    assert torch.allclose(lam.sum(-1), torch.ones(10, 3), atol=1e-5)
    perm = torch.randperm(3, generator=gen)
    lam_perm, _ = e_step(log_lik[..., perm], UNIFORM3, horizon=5, posterior=posterior,
                         one_goal_per_agent=constrained)
    assert torch.allclose(lam_perm, lam[..., perm], atol=1e-5)


def test_hard_assignment_is_the_best_injective_map():
    gen = torch.Generator().manual_seed(2)
    log_lik = torch.randn(20, 3, 4, generator=gen, dtype=torch.float64)
    onehot = hard_assignment(log_lik)
    for t in range(20):
        best = max(itertools.permutations(range(4), 3),
                   key=lambda s: sum(float(log_lik[t, i, s[i]]) for i in range(3)))
        assert onehot[t].argmax(-1).tolist() == list(best)


def _tiny_data(m: int, h: int, n: int, k: int, actions: torch.Tensor, mask: torch.Tensor | None = None):
    from lga.methods.base import TrainingData

    return TrainingData(obs=torch.zeros(m * h, n, 4), goals=torch.zeros(m * h, k, 2), actions=actions,
                        n_episodes=m, horizon=h, mask=mask)


def test_the_robust_emission_is_the_outlier_mixture_and_zero_on_padding():
    from lga.config import ModelConfig
    from lga.methods.lga import robust_log_likelihood, uniform_action_log_density
    from lga.models import DecoderSpec, GaussianPolicy

    def robust(log_lik, model, data, rate):
        return robust_log_likelihood(log_lik, uniform_action_log_density(model, data), rate, data.mask)

    m, h, n, k = 2, 3, 2, 3
    gen = torch.Generator().manual_seed(0)
    log_lik = 10 * torch.randn(m * h, n, k, generator=gen)
    actions = torch.rand(m * h, n, 2, generator=gen) * torch.tensor([2.0, 0.5]) - 1  # spans ~2 x 0.5
    mask = torch.tensor([True] * 3 + [True, False, False])
    data = _tiny_data(m, h, n, k, actions, mask)
    model = GaussianPolicy(DecoderSpec.lga_layout(8), ModelConfig(hidden=8))
    assert robust(log_lik, model, data, 0.0) is log_lik
    rate = 0.05
    span = actions[mask].flatten(0, 1)
    u = 1 / float(((span.amax(0) - span.amin(0))).prod())
    want = torch.log((1 - rate) * log_lik.double().exp() + rate * u) * mask[:, None, None]
    got = robust(log_lik, model, data, rate)
    assert torch.allclose(got.double(), want, rtol=1e-5, atol=1e-5) and (got[~mask] == 0).all()
    spec = replace(DecoderSpec.lga_layout(8), action_dim=0, n_actions=5)
    discrete = GaussianPolicy(spec, ModelConfig(hidden=8))
    floor = robust(torch.full((m * h, n, k), -1e4), discrete, _tiny_data(m, h, n, k, actions), rate)
    assert torch.allclose(floor, torch.full_like(floor, math.log(rate / 5)), atol=1e-6)


def test_one_badly_predicted_step_moves_the_chain_only_without_the_outlier_share():
    from lga.methods.chain import chain_posterior

    h, n, k = 12, 2, 2
    log_lik = torch.zeros(1, h, n, k, dtype=torch.float64)
    log_lik[0, :, 0, 0] = log_lik[0, :, 1, 1] = 3.0  # the map (0, 1) all along ...
    log_lik[0, 6, 0, 0] = log_lik[0, 6, 1, 1] = -40.0  # ... but step 6 is off-model for it
    from lga.config import ModelConfig
    from lga.methods.lga import robust_log_likelihood, uniform_action_log_density
    from lga.models import DecoderSpec, GaussianPolicy

    plain = chain_posterior(log_lik, 0.01).lam.argmax(-1)[0]  # [H, N]
    actions = torch.tensor([[-1.0, -1.0], [1.0, 1.0]]).repeat(h, 1).view(h, n, 2)  # spanning [-1, 1]^2
    model = GaussianPolicy(DecoderSpec.lga_layout(8), ModelConfig(hidden=8))
    log_u = uniform_action_log_density(model, _tiny_data(1, h, n, k, actions))
    assert log_u == pytest.approx(-math.log(4.0))
    robust = robust_log_likelihood(log_lik[0].float(), log_u, 0.05)
    held = chain_posterior(robust[None].double(), 0.01).lam.argmax(-1)[0]
    assert plain[6].tolist() == [1, 0] and (held == torch.tensor([0, 1])).all()
