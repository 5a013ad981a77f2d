"""Goals agents share (lga.methods.exclusivity, joint_chain, sharing, agent_chains), the learned
off-model share per step (lga.methods.off_model) and eps's prior, on planted data; calibration."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from lga.evaluation import reliability
from lga.methods.agent_chains import agent_chains_posterior
from lga.methods.chain import chain_posterior, switch_rate_m_step
from lga.methods.exclusivity import (
    EXCLUSIVITY_CAP,
    exclusivity_m_step,
    expected_shared_pairs,
    joint_maps,
    least_shared_pairs,
    log_partition,
    log_prior,
    shared_pairs,
)
from lga.methods.hard_em import hard_assignment
from lga.methods.joint_chain import joint_chain_posterior, joint_chain_viterbi, joint_log_joint
from lga.methods.off_model import (
    mixture_log_likelihood,
    on_model_weights,
    robust_log_likelihood,
    uncommitted_m_step,
)
from lga.methods.sharing import sharing_posterior, sharing_route


def random_log_lik(shape: tuple[int, ...], seed: int, scale: float = 2.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return scale * torch.randn(shape, generator=gen, dtype=torch.float64)


def brute_force_joint_chain(log_lik: torch.Tensor, eps: float, beta: float):
    """Every whole path of joint maps of one episode log_lik [H, N, K], enumerated under the
    chain whose first map and jump targets follow pi_beta (a jump excludes the current map).

    Returns (lambda [H, N, K], log p(a), expected switches, E[C(z_1)], E[sum C of jump targets],
    the best path [H, N], its log joint).
    """
    h, n, k = log_lik.shape
    maps = [tuple(m) for m in itertools.product(range(k), repeat=n)]
    cost = [sum(c * (c - 1) / 2 for c in np.bincount(m, minlength=k)) for m in maps]
    log_pi = np.array([-beta * c for c in cost])
    log_pi -= np.logaddexp.reduce(log_pi)
    leave = np.log1p(-np.exp(log_pi))
    paths = list(itertools.product(range(len(maps)), repeat=h))
    log_w = np.empty(len(paths))
    for j, path in enumerate(paths):
        value = log_pi[path[0]] + sum(float(log_lik[t, i, maps[path[t]][i]])
                                      for t in range(h) for i in range(n))
        for t in range(1, h):
            same = path[t] == path[t - 1]
            value += math.log1p(-eps) if same else math.log(eps) + log_pi[path[t]] - leave[path[t - 1]]
        log_w[j] = value
    log_z = float(np.logaddexp.reduce(log_w))
    w = np.exp(log_w - log_z)
    lam = np.zeros((h, n, k))
    switches = start = jumps = 0.0
    for path, wj in zip(paths, w, strict=True):
        for t in range(h):
            lam[t, range(n), maps[path[t]]] += wj
        start += wj * cost[path[0]]
        for t in range(1, h):
            if path[t] != path[t - 1]:
                switches += wj
                jumps += wj * cost[path[t]]
    best = paths[int(np.argmax(log_w))]
    return (torch.from_numpy(lam), log_z, switches, start, jumps, torch.tensor([maps[s] for s in best]),
            float(log_w.max()))


def simulate_joint(m: int, h: int, n: int, k: int, eps: float, beta: float, seed: int) -> torch.Tensor:
    """Paths of joint maps [M, H, N] drawn from the chain with the exclusivity prior pi_beta."""
    gen = torch.Generator().manual_seed(seed)
    maps = joint_maps(n, k)
    pi = torch.exp(log_prior(beta, maps, k))  # [S]
    state = torch.empty(m, h, dtype=torch.long)
    state[:, 0] = torch.multinomial(pi, m, replacement=True, generator=gen)
    for t in range(1, h):
        other = pi.expand(m, -1).clone()
        other[torch.arange(m), state[:, t - 1]] = 0.0  # a jump leaves the current map
        target = torch.multinomial(other, 1, generator=gen)[:, 0]
        jump = torch.rand(m, generator=gen, dtype=torch.float64) < eps
        state[:, t] = torch.where(jump, target, state[:, t - 1])
    return maps[state]


def planted(paths: torch.Tensor, k: int, sep: float, noise: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    onehot = torch.nn.functional.one_hot(paths, k).double()
    return sep * onehot + noise * torch.randn(onehot.shape, generator=gen, dtype=torch.float64)


# --- the exclusivity prior ---------------------------------------------------------------------------

@pytest.mark.parametrize("n,k", [(3, 3), (3, 6), (6, 2), (4, 3), (5, 1)])
def test_log_partition_and_expected_pairs_match_enumeration(n, k):
    maps = joint_maps(n, k)
    cost = shared_pairs(maps, k)
    assert float(cost.min()) == least_shared_pairs(n, k)
    for beta in (0.0, 0.8, 4.0, EXCLUSIVITY_CAP):
        weights = -beta * cost
        assert log_partition(beta, n, k) == pytest.approx(float(torch.logsumexp(weights, 0)), rel=1e-12)
        want = float((torch.softmax(weights, 0) * cost).sum())
        assert expected_shared_pairs(beta, n, k) == pytest.approx(want, rel=1e-9, abs=1e-15)
    assert expected_shared_pairs(0.0, n, k) == pytest.approx(n * (n - 1) / 2 / k)  # C(N, 2) / K


def test_beta_m_step_inverts_the_expected_pairs_and_keeps_its_range():
    for n, k in ((3, 3), (6, 2), (3, 6)):
        for beta in (0.0, 0.3, 2.5, 11.0):
            mean = expected_shared_pairs(beta, n, k)
            assert exclusivity_m_step(mean, n, k) == pytest.approx(beta, abs=1e-6)
        assert exclusivity_m_step(least_shared_pairs(n, k), n, k) == EXCLUSIVITY_CAP
        assert exclusivity_m_step(n * (n - 1) / 2, n, k) == 0.0  # every pair shared: no exclusivity


# --- the chain over joint maps against whole-chain enumeration ---------------------------------------

@pytest.mark.parametrize("n,k,h", [(2, 2, 4), (3, 2, 3), (2, 3, 3)])
@pytest.mark.parametrize("eps,beta", [(0.3, 0.0), (0.05, 1.5), (0.2, EXCLUSIVITY_CAP)])
def test_joint_forward_backward_and_viterbi_match_enumeration_with_sharing(n, k, h, eps, beta):
    log_lik = random_log_lik((2, h, n, k), seed=n * 10 + k)
    maps = joint_maps(n, k)
    prior = log_prior(beta, maps, k)
    post = joint_chain_posterior(log_lik, eps, prior, maps, shared_pairs(maps, k))
    path = joint_chain_viterbi(log_lik, eps, prior, maps)
    for e in range(2):
        lam, log_z, switches, start, jumps, best, best_value = brute_force_joint_chain(log_lik[e], eps, beta)
        assert torch.allclose(post.lam[e], lam, atol=1e-10)
        assert float(post.log_evidence[e]) == pytest.approx(log_z, rel=1e-12)
        assert float(post.switches[e]) == pytest.approx(switches, rel=1e-9, abs=1e-13)
        assert float(post.start_pairs[e]) == pytest.approx(start, rel=1e-9, abs=1e-13)
        assert float(post.jump_pairs[e]) == pytest.approx(jumps, rel=1e-9, abs=1e-13)
        assert torch.equal(path[e], best)
        assert float(joint_log_joint(log_lik[e:e + 1], eps, prior, maps, path[e:e + 1])[0]) == \
            pytest.approx(best_value, rel=1e-12)


def test_at_the_cap_the_joint_chain_is_the_one_goal_per_agent_chain():
    log_lik = random_log_lik((4, 6, 3, 4), seed=3)
    eps = 0.1
    one_goal = chain_posterior(log_lik, eps)
    joint = sharing_posterior(log_lik, eps, EXCLUSIVITY_CAP)
    assert joint.route == "joint"
    assert torch.allclose(joint.lam, one_goal.lam, atol=1e-9)
    assert joint.log_evidence == pytest.approx(one_goal.log_evidence, rel=1e-9)
    assert joint.switches == pytest.approx(one_goal.expected_switches, rel=1e-6)
    # past the enumeration limit the route is the one-goal chain itself
    past = sharing_posterior(log_lik, eps, EXCLUSIVITY_CAP, max_joint_maps=10)
    assert past.route == "one-goal" and torch.equal(past.lam, one_goal.lam)
    assert sharing_route(3, 2, EXCLUSIVITY_CAP, max_joint_maps=4) == "agents"  # K < N: no injective maps


# --- EM on planted data --------------------------------------------------------------------------

@pytest.mark.parametrize("beta_true", [0.0, 1.0])
def test_em_recovers_a_planted_exclusivity_from_the_cap(beta_true):
    # Maps drawn from pi_beta (3 agents on 3 goals; with beta = 0 a third of the episodes start
    # with every agent alone, with beta = 1 three in five); log-likelihoods separate the planted
    # goal by 4 nats. EM starts at the cap, where sharing costs 30 nats, as training does.
    m, h, n, k, eps = 300, 8, 3, 3, 0.05
    paths = simulate_joint(m, h, n, k, eps, beta_true, seed=1)
    log_lik = planted(paths, k, sep=4.0, noise=1.0, seed=2)
    beta = EXCLUSIVITY_CAP
    for _ in range(6):
        post = sharing_posterior(log_lik, eps, beta)
        beta = exclusivity_m_step(post.pairs / post.draws, n, k)
    assert beta == pytest.approx(beta_true, abs=0.25)


def test_on_exclusive_data_beta_stays_at_the_cap():
    m, h, n, k = 200, 8, 3, 3
    paths = simulate_joint(m, h, n, k, 0.05, EXCLUSIVITY_CAP, seed=3)
    log_lik = planted(paths, k, sep=4.0, noise=1.0, seed=4)
    post = sharing_posterior(log_lik, 0.05, EXCLUSIVITY_CAP)
    assert exclusivity_m_step(post.pairs / post.draws, n, k) > 20


def test_eps_stays_near_zero_on_20_planted_static_episodes_only_with_its_prior():
    # 20 static episodes whose evidence is weak (1 nat between goals, noise sd 1.3): the maximum
    # likelihood eps explains noise as switches (it settles near 0.02); the prior's 1000
    # switch-free pseudo-transitions take eps below 1e-3.
    m, h, n, k = 20, 25, 3, 3
    paths = simulate_joint(m, h, n, k, 0.0, EXCLUSIVITY_CAP, seed=5)
    log_lik = planted(paths, k, sep=1.0, noise=1.3, seed=6)

    def em(prior: float) -> float:
        eps = 0.05
        for _ in range(10):
            post = sharing_posterior(log_lik, eps, EXCLUSIVITY_CAP)
            eps = switch_rate_m_step(post.switches, m * (h - 1), post.n_states, prior)
        return eps

    assert em(1000.0) <= 1e-3
    assert em(0.0) > 3e-3


def test_per_agent_chains_recover_planted_goals_and_the_mean_field_balances():
    # 8 agents on 2 goals (256 maps, treated as past the limit), half on each goal, evidence 2 nats.
    m, h, n, k = 40, 6, 8, 2
    gen = torch.Generator().manual_seed(7)
    goals = torch.stack([torch.randperm(n, generator=gen) % k for _ in range(m)])  # balanced  [M, N]
    paths = goals[:, None].expand(m, h, n)
    log_lik = planted(paths, k, sep=2.0, noise=1.0, seed=8)
    post = sharing_posterior(log_lik, 1e-3, 2.0, max_joint_maps=16)
    assert post.route == "agents"
    assert float((post.lam.argmax(-1) == paths).double().mean()) > 0.97
    # no evidence at all: the mean field alone spreads the agents evenly between the goals
    flat = agent_chains_posterior(torch.zeros(1, 3, 4, 2, dtype=torch.float64), 1e-3, 3.0)
    assert torch.allclose(flat.lam, torch.full_like(flat.lam, 0.5), atol=1e-9)
    assert flat.start_pairs.item() == pytest.approx(4 * 3 / 2 / 2)


def test_hard_em_with_fewer_goals_takes_the_best_balanced_map():
    log_lik = random_log_lik((6, 5, 2), seed=9)
    onehot = hard_assignment(log_lik)
    for t in range(6):
        balanced = [z for z in itertools.product(range(2), repeat=5) if max(np.bincount(z, minlength=2)) <= 3]
        best = max(balanced, key=lambda z: sum(float(log_lik[t, i, z[i]]) for i in range(5)))
        assert onehot[t].argmax(-1).tolist() == list(best)


# --- agents that commit late: the uncommitted share per step ------------------------------------

def _late_start(m: int, h: int, n: int, k: int):
    """Static planted data whose first 4 steps every goal explains about as well, with noise (a
    decoder that learned "at rest, stay" from them) and the agent's own position better (holding
    still), after which the planted goal leads by 3 nats and holding is far off:
    (paths, log_lik [T, N, K], log_self [T, N])."""
    paths = simulate_joint(m, h, n, k, 0.0, EXCLUSIVITY_CAP, seed=10)
    log_lik = planted(paths, k, sep=3.0, noise=1.0, seed=11)
    gen = torch.Generator().manual_seed(12)
    log_lik[:, :4] = 2.0 + 1.5 * torch.randn(m, 4, n, k, generator=gen, dtype=torch.float64)
    log_self = torch.full((m, h, n), -20.0, dtype=torch.float64)
    log_self[:, :4] = 4.0
    return paths, log_lik.flatten(0, 1), log_self.flatten(0, 1)


def test_a_late_start_is_learned_as_uncommitted_steps_and_needs_no_switch():
    m, h, n, k = 60, 12, 3, 3
    paths, log_lik, log_self = _late_start(m, h, n, k)
    log_u, rate = -1.5, 0.05
    share = torch.full((h,), 0.01, dtype=torch.float64)
    eps = 0.05
    for _ in range(8):
        emission, free = mixture_log_likelihood(log_lik.clone(), log_u, rate, log_self, share)
        post = sharing_posterior(emission.view(m, h, n, k), eps, EXCLUSIVITY_CAP)
        eps = switch_rate_m_step(post.switches, m * (h - 1), post.n_states, 1000.0)
        weights, taken, steps = on_model_weights(post.lam.flatten(0, 1), emission, free, share, log_self, h)
        share = uncommitted_m_step(taken, steps, rate)
    assert (share[:4] > 0.85).all() and (share[4:] < 0.05).all()  # pooled by 20 pseudo agent-steps
    assert bool((post.lam.argmax(-1) == paths).all())  # the waiting steps carry the later goal
    assert eps < 1e-3
    assert float(weights.view(m, h, n, k)[:, :4].sum(-1).mean()) < 0.05  # the decoder hardly fits them


def test_without_the_uncommitted_share_the_late_start_is_explained_by_goals():
    # the same data with only the uniform share: the waiting steps' noise between goals is what
    # the chain reads there, and it switches to explain it
    m, h, n, k = 60, 12, 3, 3
    paths, log_lik, _ = _late_start(m, h, n, k)
    emission = robust_log_likelihood(log_lik, -1.5, 0.05)
    post = sharing_posterior(emission.view(m, h, n, k), 0.05, EXCLUSIVITY_CAP)
    assert float((post.lam.argmax(-1) == paths)[:, :4].double().mean()) < 0.9


def test_on_model_weights_split_lambda_by_the_mixture():
    log_pi = torch.tensor([[[0.5, -3.0]], [[-9.0, 1.0]]], dtype=torch.float64)  # [T=2, N=1, K=2]
    log_self = torch.tensor([[-1.0], [2.0]], dtype=torch.float64)  # [T, N]
    log_u, rate, share = -1.0, 0.1, torch.tensor([0.2], dtype=torch.float64)
    emission, free = mixture_log_likelihood(log_pi.clone(), log_u, rate, log_self, share)
    goal = 0.7 * log_pi.exp()
    held = 0.2 * log_self.exp()[..., None]
    total = goal + 0.1 * math.exp(log_u) + held
    assert torch.allclose(emission, total.log(), atol=1e-12)
    lam = torch.tensor([[[0.7, 0.3]], [[0.4, 0.6]]], dtype=torch.float64)
    weights, taken, steps = on_model_weights(lam, emission.clone(), free, share, log_self, 1)
    assert torch.allclose(weights, lam * goal / total, atol=1e-12)
    assert float(taken[0]) == pytest.approx(float((lam * held / total).sum()), rel=1e-12)
    assert float(steps[0]) == 2


# --- calibration -------------------------------------------------------------------------------------

def test_expected_calibration_error_of_planted_confidences():
    # 300 pairs at confidence 0.95 of which 285 are right (calibrated), 100 at 0.65 of which 45
    # are right (20 points overconfident): ECE = 0.75 * 0 + 0.25 * 0.2 = 0.05, each bin weighted
    # by its pairs (unweighted, the two bins would give 0.1).
    lam = np.zeros((1, 400, 1, 2))
    lam[0, :300, 0] = [0.95, 0.05]
    lam[0, 300:, 0] = [0.65, 0.35]
    labels = np.zeros((1, 400, 1), dtype=np.int64)
    labels[0, 285:300] = 1
    labels[0, 345:400] = 1
    rel = reliability(lam, labels)
    assert rel.ece == pytest.approx(0.05, abs=1e-12)
    assert rel.count[9] == 300 and rel.count[6] == 100 and rel.count.sum() == 400
    assert rel.accuracy[9] == pytest.approx(0.95) and rel.accuracy[6] == pytest.approx(0.45)
    mask = np.zeros((1, 400), dtype=bool)
    mask[0, :300] = True  # only the calibrated pairs are real
    assert reliability(lam, labels, mask).ece == pytest.approx(0.0, abs=1e-12)
