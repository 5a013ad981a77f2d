"""The temporal posterior (lga.methods.chain): whole-chain enumeration, limits, planted data."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import lga.methods.chain as chain
import lga.methods.segments as segments
from lga.methods.chain import EPS_FLOOR, chain_log_joint, chain_posterior, chain_viterbi, switch_rate_m_step
from lga.methods.lga import assignment_posterior, injective_maps, sinkhorn_posterior
from lga.methods.segments import segment_chain_posterior

TINY = [(2, 2, 4), (2, 3, 3), (3, 3, 3)]  # (N, K, H): 16, 216 and 216 whole chains


def _log(x: float) -> float:
    return math.log(x) if x > 0 else -math.inf


def brute_force_chain(log_lik: torch.Tensor, eps: float):
    """Every whole path of maps of one episode log_lik [H, N, K], enumerated.

    Returns (lambda [H, N, K], log p(a), expected switches, the best path [H, N], its log p(a, path)).
    """
    h, n, k = log_lik.shape
    maps = list(itertools.permutations(range(k), n))
    p = len(maps)
    stay, move = _log(1 - eps), (_log(eps / (p - 1)) if p > 1 else -math.inf)
    paths = list(itertools.product(range(p), repeat=h))
    log_w = np.empty(len(paths))
    for j, path in enumerate(paths):
        log_w[j] = -math.log(p) + sum(float(log_lik[t, i, maps[path[t]][i]])
                                      for t in range(h) for i in range(n))
        log_w[j] += sum(stay if path[t] == path[t - 1] else move for t in range(1, h))
    log_z = float(np.logaddexp.reduce(log_w))
    w = np.exp(log_w - log_z)
    lam = np.zeros((h, n, k))
    for path, wj in zip(paths, w, strict=True):
        for t in range(h):
            lam[t, range(n), maps[path[t]]] += wj
    switches = 0.0  # each step's switch mass summed in log space: accurate when tiny
    for t in range(1, h):
        jumped = np.array([path[t] != path[t - 1] for path in paths])
        switches += math.exp(float(np.logaddexp.reduce(log_w[jumped])) - log_z)
    best = paths[int(np.argmax(log_w))]
    return (torch.from_numpy(lam), log_z, switches, torch.tensor([maps[s] for s in best]),
            float(log_w.max()))


def simulate_paths(m: int, h: int, n: int, k: int, eps: float, seed: int) -> torch.Tensor:
    """Paths of maps [M, H, N] drawn from the stay-or-jump prior (a jump picks another map)."""
    rng = np.random.default_rng(seed)
    maps = injective_maps(n, k).numpy()
    p = len(maps)
    state = np.empty((m, h), dtype=np.int64)
    state[:, 0] = rng.integers(p, size=m)
    for t in range(1, h):
        other = (state[:, t - 1] + 1 + rng.integers(p - 1, size=m)) % p  # uniform among others
        state[:, t] = np.where(rng.random(m) < eps, other, state[:, t - 1])
    return torch.from_numpy(maps[state])


def planted(paths: torch.Tensor, k: int, sep: float, noise: float, seed: int) -> torch.Tensor:
    """log_lik [M, H, N, K]: sep for the planted goal, plus Gaussian noise on every entry."""
    gen = torch.Generator().manual_seed(seed)
    onehot = torch.nn.functional.one_hot(paths, k).double()
    return sep * onehot + noise * torch.randn(onehot.shape, generator=gen, dtype=torch.float64)


def random_log_lik(shape: tuple[int, ...], seed: int, scale: float = 2.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return scale * torch.randn(shape, generator=gen, dtype=torch.float64)


# --- exact forward-backward and Viterbi against whole-chain enumeration ---------------------------

@pytest.mark.parametrize("n,k,h", TINY)
@pytest.mark.parametrize("eps", [0.3, 0.02])
def test_forward_backward_matches_enumeration_of_whole_chains(n, k, h, eps):
    log_lik = random_log_lik((2, h, n, k), seed=n * 10 + k)
    post = chain_posterior(log_lik, eps)
    lam, log_evidence, switches = post.lam, post.log_evidence, post.expected_switches
    seg_lam, seg_log_z, seg_switches = segment_chain_posterior(log_lik, eps, exact_segments=True)
    truth = [brute_force_chain(log_lik[e], eps) for e in range(2)]
    assert torch.allclose(lam, torch.stack([t[0] for t in truth]), atol=1e-10)
    assert math.isclose(log_evidence, sum(t[1] for t in truth), rel_tol=1e-12)
    assert math.isclose(switches, sum(t[2] for t in truth), rel_tol=1e-10)
    assert torch.allclose(post.episode_evidence, torch.tensor([t[1] for t in truth], dtype=torch.float64),
                          rtol=1e-12, atol=0)
    assert torch.allclose(post.episode_switches, torch.tensor([t[2] for t in truth], dtype=torch.float64),
                          rtol=1e-10, atol=1e-14)
    # the segment recursion (the large-N route) with exact segments is the same chain
    assert torch.allclose(seg_lam, lam, atol=1e-10)
    assert math.isclose(float(seg_log_z.sum()), log_evidence, rel_tol=1e-12)
    assert math.isclose(float(seg_switches.sum()), switches, rel_tol=1e-10)


@pytest.mark.parametrize("n,k,h", TINY)
@pytest.mark.parametrize("eps", [0.3, 0.02, 0.0])
def test_viterbi_is_the_best_whole_chain_on_both_routes(n, k, h, eps):
    log_lik = random_log_lik((3, h, n, k), seed=n * 10 + k + 1)
    truth = [brute_force_chain(log_lik[e], eps) for e in range(3)]
    best = torch.stack([t[3] for t in truth])
    assert torch.equal(chain_viterbi(log_lik, eps), best)  # O(P) per step over the maps
    assert torch.equal(chain_viterbi(log_lik, eps, max_exact_maps=0), best)  # segments + Hungarian
    assert torch.allclose(chain_log_joint(log_lik, eps, best),
                          torch.tensor([t[4] for t in truth], dtype=torch.float64), atol=1e-10)


def test_rare_switches_keep_their_relative_accuracy():
    # Sharp static episodes (40 nats per agent-step): the switch mass (2.5e-29 at eps = 1e-12,
    # 2.6e-19 at 0.01) comes from maps whose filtered and smoothed mass sit far below 1e-16 of
    # the winner's; 1 - p(stay), or the others' mass as 1 - p(winner), would lose it.
    paths = simulate_paths(2, 4, 2, 3, 0.0, seed=3)
    log_lik = planted(paths, 3, sep=40.0, noise=1.0, seed=4)
    for eps in [1e-12, 0.01]:
        switches = chain_posterior(log_lik, eps).expected_switches
        _, _, seg_switches = segment_chain_posterior(log_lik, eps, exact_segments=True)
        truth = sum(brute_force_chain(log_lik[e], eps)[2] for e in range(2))
        assert 0 < truth < 1e-10
        assert math.isclose(switches, truth, rel_tol=1e-6)
        # The segment route reads a switch off segment evidences (1 - Z_ab / (P Z_a Z_b)), good
        # to ~1e-13 of the reset mass (~eps per step): far below what eps's M-step can see.
        assert abs(float(seg_switches.sum()) - truth) < 1e-10 * eps * 2 * 3


# --- the limits: eps -> 0 is the episode-tied posterior, eps = 1 - 1/P the per-step one ----------

def test_eps_zero_is_the_episode_tied_posterior_and_small_eps_tends_to_it():
    m, h, n, k = 6, 8, 3, 4
    log_lik = random_log_lik((m, h, n, k), seed=5)
    tied, log_z = assignment_posterior(log_lik.sum(1))  # today's episode-tied posterior
    p = math.perm(k, n)
    lam, log_evidence, switches = chain_posterior(log_lik, 0.0)[:3]
    assert torch.allclose(lam, tied[:, None].expand(m, h, n, k), atol=1e-12, rtol=0)
    assert math.isclose(log_evidence, float(log_z.sum()) - m * math.log(p), rel_tol=1e-12)
    assert switches == 0.0
    # eps -> 0 is continuous: the gap closes linearly in eps, to 1e-9 well before eps = 0
    gap = {eps: (chain_posterior(log_lik, eps).lam - tied[:, None]).abs().max().item()
           for eps in (1e-10, 1e-13, 1e-16)}
    assert gap[1e-16] < 1e-9
    assert gap[1e-10] / gap[1e-13] == pytest.approx(1e3, rel=0.05)


def test_eps_at_the_cap_is_the_per_step_posterior():
    m, h, n, k = 3, 5, 2, 3
    log_lik = random_log_lik((m, h, n, k), seed=6)
    per_step, _ = assignment_posterior(log_lik.reshape(m * h, n, k))
    lam = chain_posterior(log_lik, 1 - 1 / math.perm(k, n)).lam
    assert torch.allclose(lam.reshape(m * h, n, k), per_step, atol=1e-12)


# --- eps's M-step -----------------------------------------------------------------------------------

def test_switch_rate_m_step_is_the_switch_share_within_floor_and_cap():
    assert switch_rate_m_step(19.0, 190, 6) == pytest.approx(0.1)
    assert switch_rate_m_step(0.0, 190, 6) == EPS_FLOOR
    assert switch_rate_m_step(190.0, 190, 6) == pytest.approx(5 / 6)  # 1 - 1/P
    assert switch_rate_m_step(0.0, 0, 6) == EPS_FLOOR  # one step: no transition


@pytest.mark.parametrize("start", [0.4, 1e-3])
@pytest.mark.parametrize("n,m", [(3, 400), (8, 150)])  # exact route; 8! maps: segment route
def test_em_on_eps_recovers_a_planted_switch_rate(n, m, start):
    # M episodes x 9 transitions of N = K agents under eps = 0.08 (N=3: 284 switches realised in
    # 3600 transitions; N=8: 108 in 1350), with log-likelihoods that separate the planted goal by
    # 6 nats (noise sd 1). The E-step is then nearly certain, so EM's fixed point is the
    # labelled estimate (realised switches / transitions) within a few 1e-3; both are within 4
    # binomial sd (0.018 and 0.030) of the planted rate.
    h, k, eps_true = 10, n, 0.08
    paths = simulate_paths(m, h, n, k, eps_true, seed=7)
    log_lik = planted(paths, k, sep=6.0, noise=1.0, seed=8)
    realised = float((paths[:, 1:] != paths[:, :-1]).any(-1).sum()) / (m * (h - 1))
    eps = start
    for _ in range(8):
        expected_switches = chain_posterior(log_lik, eps).expected_switches
        eps = switch_rate_m_step(expected_switches, m * (h - 1), math.perm(k, n))
    assert abs(eps - realised) < 3e-3
    assert abs(eps - eps_true) < 4 * math.sqrt(eps_true * (1 - eps_true) / (m * (h - 1)))


@pytest.mark.parametrize("method", ["lga", "hard-em-viterbi"])
def test_ragged_episodes_learn_eps_from_their_real_steps_only(method, monkeypatch):
    # Episodes of lengths 3..10 padded to H = 10 (log-likelihood 0 on padding, as
    # base.log_likelihood masks it): eps's M-step must equal the one over the episodes cut to
    # their own lengths -- the padded tail, crossed on the prior, adds no switches.
    import lga.methods.hard_em as hard_em_module
    import lga.methods.lga as lga_module
    from lga.config import preset_config
    from lga.methods import make_method
    from lga.methods.base import TrainingData

    m, h, n, k, eps = 30, 10, 3, 3, 0.15
    lengths = np.random.default_rng(3).integers(3, h + 1, size=m)
    lengths[0] = h
    log_lik = planted(simulate_paths(m, h, n, k, eps, seed=4), k, sep=1.5, noise=1.0, seed=5)
    mask = torch.from_numpy(np.arange(h)[None, :] < lengths[:, None])  # [M, H]
    log_lik = log_lik * mask[..., None, None]
    data = TrainingData(obs=torch.zeros(m * h, n, 4), goals=torch.zeros(m * h, k, 2),
                        actions=torch.zeros(m * h, n, 2), n_episodes=m, horizon=h, mask=mask.flatten())
    assert data.transitions() == (int((lengths - 1).sum()), int((h - lengths).sum()))
    module = lga_module if method == "lga" else hard_em_module
    monkeypatch.setattr(module, "log_likelihood", lambda model, data: log_lik.flatten(0, 1).float())
    learner = make_method(preset_config(method, switch_rate=eps, outlier_rate=0.0), None)  # type: ignore[arg-type]
    learner.assign(None, data, 1)
    cut = [log_lik[j:j + 1, :lengths[j]] for j in range(m)]
    if method == "lga":
        switches = sum(chain_posterior(c, eps).expected_switches for c in cut)
    else:
        switches = sum(float((p[:, 1:] != p[:, :-1]).any(-1).sum()) for p in (chain.chain_viterbi(c, eps)
                                                                           for c in cut))
    assert learner.eps == pytest.approx(switches / (lengths - 1).sum(), rel=1e-5)


def test_em_on_static_data_drives_eps_to_the_floor_and_the_tied_posterior():
    m, h, n, k = 50, 10, 3, 3
    paths = simulate_paths(m, h, n, k, 0.0, seed=9)
    log_lik = planted(paths, k, sep=3.0, noise=1.0, seed=10)
    eps = 0.2
    for _ in range(6):
        eps = switch_rate_m_step(chain_posterior(log_lik, eps).expected_switches, m * (h - 1), 6)
    assert eps == EPS_FLOOR
    tied, _ = assignment_posterior(log_lik.sum(1))
    assert (chain_posterior(log_lik, eps).lam - tied[:, None]).abs().max() < 1e-4


# --- properties -------------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(1.0, 1e4), st.sampled_from([0.0, 1e-9, 0.1, 0.5, 1.0]),
       st.sampled_from([5040, 0]), st.sampled_from([3, 4]))
def test_rows_sum_to_one_goal_permutation_permutes_lambda_and_no_nan(seed, scale, eps_share,
                                                                     max_exact_maps, k):
    m, h, n = 2, 5, 3
    eps = eps_share * (1 - 1 / math.perm(k, n))  # 1.0: the cap
    log_lik = random_log_lik((m, h, n, k), seed, scale)  # extreme log-likelihoods included
    lam, log_evidence, switches = chain_posterior(log_lik, eps, max_exact_maps)[:3]
    assert torch.isfinite(lam).all() and math.isfinite(log_evidence)
    assert 0.0 <= switches <= m * (h - 1) + 1e-9
    assert torch.allclose(lam.sum(-1), torch.ones(m, h, n, dtype=torch.float64), atol=1e-9)
    perm = torch.randperm(k, generator=torch.Generator().manual_seed(seed))
    lam_perm, log_evidence_perm = chain_posterior(log_lik[..., perm], eps, max_exact_maps)[:2]
    assert torch.allclose(lam_perm, lam[..., perm], atol=1e-6)
    assert math.isclose(log_evidence_perm, log_evidence, rel_tol=1e-9, abs_tol=1e-6)
    path = chain_viterbi(log_lik, eps, max_exact_maps)
    assert path.shape == (m, h, n) and (path.sort(-1).values.diff(dim=-1) > 0).all()  # injective


def test_episode_chunks_do_not_change_the_result(monkeypatch):
    log_lik = random_log_lik((7, 6, 3, 4), seed=11)
    monkeypatch.setattr(chain, "CHUNK_ELEMENTS", 300)  # a few episodes per chunk on both routes
    for mx, route in ((5040, chain.exact_chain_posterior), (0, segment_chain_posterior)):
        whole = route(log_lik, 0.1)  # the route itself, on all episodes at once
        part = chain_posterior(log_lik, 0.1, mx)
        assert torch.allclose(part.lam, whole[0], atol=1e-12)
        assert math.isclose(part.log_evidence, float(whole[1].sum()), rel_tol=1e-12)
        assert math.isclose(part.expected_switches, float(whole[2].sum()), rel_tol=1e-9)
    whole_path = chain.exact_chain_viterbi(log_lik, 0.1)
    assert torch.equal(chain_viterbi(log_lik, 0.1), whole_path)
    assert torch.equal(chain_viterbi(log_lik, 0.1, max_exact_maps=0), whole_path)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="K >= N"):
        chain_posterior(torch.zeros(1, 2, 3, 2), 0.1)
    with pytest.raises(ValueError, match="outside"):
        chain_posterior(torch.zeros(1, 2, 2, 2), 0.6)  # P = 2: the cap is 1/2
    with pytest.raises(ValueError, match="finite"):
        chain_posterior(torch.full((1, 2, 2, 2), -math.inf), 0.1)


# --- the segment route past the enumeration limit ----------------------------------------------------

@pytest.mark.parametrize("n,k", [(3, 3), (4, 5), (5, 5)])
def test_segment_route_agrees_with_the_exact_chain_on_planted_switches(n, k):
    # Switching data, the planted goal 2 nats above the rest (noise sd 1). The route's only
    # approximation is each segment's Sinkhorn posterior, as in today's large-N E-step.
    # Measured over 3 seeds for (N, K) in {3..6} (benchmarks/estep_chain.py --agreement):
    # argmax agreement >= 0.994, mean |lambda diff| <= 0.0032, single entries off by up to 0.43
    # (ambiguous steps beside a switch), the log evidence 0.27-0.63 nats per episode below the
    # exact one (the Bethe estimate is a lower bound), expected switches 3-7 % fewer.
    m, h, eps = 20, 25, 0.05
    paths = simulate_paths(m, h, n, k, eps, seed=12)
    log_lik = planted(paths, k, sep=2.0, noise=1.0, seed=13)
    exact = chain_posterior(log_lik, eps)
    approx = chain_posterior(log_lik, eps, max_exact_maps=0)
    diff = (exact.lam - approx.lam).abs()
    assert (exact.lam.argmax(-1) == approx.lam.argmax(-1)).double().mean() >= 0.985
    assert diff.mean() < 0.005 and diff.max() < 0.6
    assert 0 < (exact.log_evidence - approx.log_evidence) / m < 1.0
    assert abs(exact.expected_switches - approx.expected_switches) < 0.15 * exact.expected_switches


def test_scaled_sinkhorn_is_log_space_sinkhorn_and_falls_back_where_a_column_underflows():
    price = torch.zeros(30, 5, dtype=torch.float64)
    log_a = random_log_lik((30, 5, 5), seed=17)
    scaled = segments._sinkhorn_scaled(log_a, price, 30, 1e-6)  # no underflow: no fallback
    reference = segments._sinkhorn_log(log_a, price, 30, 1e-6)
    assert torch.isfinite(scaled).all()
    assert torch.allclose(torch.softmax(log_a + scaled[:, None], -1),
                          torch.softmax(log_a + reference[:, None], -1), atol=1e-6)
    extreme = random_log_lik((30, 5, 5), seed=17, scale=1e4)  # whole columns of exp underflow
    assert not torch.isfinite(segments._sinkhorn_scaled(extreme, price, 30, 1e-6)).all()
    fitted, log_perm = segments._sinkhorn_bethe(extreme, price, 30, 1e-6)
    assert torch.isfinite(fitted).all() and torch.isfinite(log_perm).all()
    reference = segments._sinkhorn_log(extreme, price, 30, 1e-6)
    assert torch.allclose(torch.softmax(extreme + fitted[:, None], -1),
                          torch.softmax(extreme + reference[:, None], -1), atol=1e-6)


def test_segment_route_with_eps_zero_is_todays_sinkhorn_posterior():
    log_lik = random_log_lik((4, 10, 9, 9), seed=14, scale=0.3)  # 9! maps: past the limit
    lam, _, switches = chain_posterior(log_lik, 0.0)[:3]
    sinkhorn, _ = sinkhorn_posterior(log_lik.sum(1))
    assert torch.allclose(lam, sinkhorn[:, None].expand_as(lam), atol=1e-8)
    assert switches == 0.0


def test_viterbi_past_the_limit_is_exact_and_finds_planted_paths():
    paths = simulate_paths(4, 12, 8, 8, 0.15, seed=15)  # 8! = 40320 maps: past the limit
    log_lik = planted(paths, 8, sep=3.0, noise=1.0, seed=16)
    found = chain_viterbi(log_lik, 0.15)  # segments + Hungarian
    assert torch.equal(found, chain_viterbi(log_lik, 0.15, max_exact_maps=40320))  # over the maps
    assert torch.equal(found, paths)
