"""Decoders chosen from the dataset: a categorical head for discrete actions, a conv encoder for
images, any goal dimension, padded steps left out; every method sees log pi(a | o, g)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lga.api import infer
from lga.config import ORACLES, ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.env.policy_inputs import all_goal_inputs
from lga.evaluation import assignment_accuracy
from lga.methods import inferred_assignment
from lga.methods.base import TrainingData, log_likelihood
from lga.models import DecoderSpec, GaussianPolicy, Inputs
from lga.runs import load_run
from lga.trainer import train


def small(method: str = "lga", iterations: int = 8, seed: int = 0):
    return replace(preset_config(method), iterations=iterations, max_iterations=iterations, seed=seed,
                   steps_per_iteration=60, step_epochs=None, model=ModelConfig(hidden=64))


def test_spec_from_each_kind_of_data():
    # lga's expert clips its actions at +-1: the spec reads those bounds off the data
    clipped = ((-1.0, 1.0), (-1.0, 1.0))
    assert DecoderSpec.from_demonstrations(generate_demonstrations(2, seed=0)) == \
        replace(DecoderSpec.lga_layout(10), clipped=clipped)
    d = planted(4, image=True)
    spec = DecoderSpec.from_demonstrations(d)
    assert spec.image and spec.goal_dim == 3 and spec.action_dim == 3 and not spec.discrete
    assert spec.clipped == ()  # Gaussian actions: no value is held twice
    assert DecoderSpec.from_dict(spec.to_dict()) == spec


def test_the_lga_layout_scores_as_the_paper_inputs():
    """The vector decoder on lga's own data scores as the policy input of format 1 (the split
    first layer changes only the float rounding: W (g - p) is computed as W g - W p)."""
    demos = generate_demonstrations(3, seed=1)
    data = TrainingData.from_demonstrations(demos)
    torch.manual_seed(0)
    model = GaussianPolicy(data.in_dim, ModelConfig(hidden=16))
    x = all_goal_inputs(data.obs, data.goals)  # [T, N, K, D+2], obs[..., 2:4] as the position
    ref = model.log_prob(x, data.actions[:, :, None, :].expand(*x.shape[:-1], 2))
    torch.testing.assert_close(log_likelihood(model, data), ref.detach(), rtol=0, atol=1e-5)


def test_categorical_head_is_a_normalised_distribution():
    spec = DecoderSpec(obs_shape=(6,), goal_dim=2, action_dim=0, n_actions=5)
    torch.manual_seed(0)
    model = GaussianPolicy(spec, ModelConfig(hidden=16))
    x = Inputs(torch.randn(7, 6), None, torch.randn(7, 2))
    all_actions = torch.stack([model.log_prob(x, torch.full((7,), a)) for a in range(5)], -1)  # [7, 5]
    torch.testing.assert_close(all_actions.exp().sum(-1), torch.ones(7))
    assert torch.equal(model.mean_action(x), all_actions.argmax(-1))


@pytest.mark.parametrize("spec", [DecoderSpec(obs_shape=(6,), goal_dim=3, feature_dim=2, n_actions=4),
                                  DecoderSpec(obs_shape=(1, 8, 8), goal_dim=2, feature_dim=2)])
def test_candidates_score_as_single_rows(spec: DecoderSpec):
    """score_goals (the first layer split, each observation encoded once) equals log_prob row by
    row, with positions (relative goals) and without (absolute goals), for every goal or a pick."""
    torch.manual_seed(0)
    model = GaussianPolicy(spec, ModelConfig(hidden=16))
    c, n, k, g = 3, 2, 4, spec.goal_dim
    obs = torch.rand(c, n, *spec.obs_shape)
    feats, goals, pos = torch.randn(c, n, 2), torch.randn(c, k, g), torch.randn(c, n, g)
    act = torch.randint(0, 4, (c, n)) if spec.discrete else torch.randn(c, n, spec.action_dim)
    picked = torch.stack([torch.randperm(k)[:3] for _ in range(c * n)]).view(c, n, 3)
    for positions in (pos, None):
        got = model.score_goals(obs, feats, goals, positions, act)  # [c, N, K]
        some = model.score_goals(obs, feats, goals, positions, act, picked)  # [c, N, 3]
        for j in range(k):
            goal_in = goals[:, j, None].expand(c, n, g) - (0 if positions is None else positions)  # [c, N, G]
            want = model.log_prob(Inputs(obs, feats, goal_in), act)
            torch.testing.assert_close(got[:, :, j], want)
            hit = picked == j
            torch.testing.assert_close(some[hit], want.unsqueeze(-1).expand_as(picked)[hit])


def planted(m: int, image: bool, seed: int = 0) -> Demonstrations:
    """Agents at 3-D positions move toward their own goal (a hidden injective map, per episode);
    the observation carries no position: images of noise, or a shuffled vector with the velocity."""
    rng = np.random.default_rng(seed)
    h, n, k, g = 10, 2, 3, 3
    goals = rng.uniform(-1, 1, (m, 1, k, g)).repeat(h + 1, 1)
    z = np.stack([rng.permutation(k)[:n] for _ in range(m)])  # [M, N]
    pos = np.zeros((m, h + 1, n, g))
    pos[:, 0] = rng.uniform(-1, 1, (m, n, g))
    acts = np.zeros((m, h, n, g))
    own = np.take_along_axis(goals[:, 0], z[..., None].repeat(g, -1), 1)  # [M, N, G]
    for t in range(h):
        acts[:, t] = 0.5 * (own - pos[:, t]) + rng.normal(0, 0.02, (m, n, g))
        pos[:, t + 1] = pos[:, t] + 0.2 * acts[:, t]
    if image:
        obs = rng.integers(0, 256, (m, h + 1, n, 1, 8, 8), dtype=np.uint8)
    else:
        vel = np.concatenate([np.zeros((m, 1, n, g)), 0.2 * acts], 1)
        obs = np.concatenate([rng.normal(size=(m, h + 1, n, 2)), vel], -1)[..., [3, 0, 4, 1, 2]]
    return Demonstrations.from_arrays(obs, acts, goals, assignments=z[:, None].repeat(h, 1), positions=pos)


@pytest.mark.parametrize("image", [False, True], ids=["shuffled-vector", "image"])
def test_lga_recovers_the_assignment_of_unusual_data(image: bool, tmp_path: Path):
    demos = planted(40, image)
    cfg = small()
    model = train(demos, cfg, run_dir=tmp_path / "run").model
    lam = inferred_assignment(model, cfg, demos.unlabeled())
    assert assignment_accuracy(lam, demos.hidden_assignments)["acc_step"] >= 0.95


@pytest.mark.parametrize("positions", [True, False])
def test_a_run_on_vectors_of_any_width_reopens_and_infers_the_same(positions: bool, tmp_path: Path):
    # Without positions, 2-D forces and 2-D goals, a width-5 observation has the spec lga's own
    # layout would have at that width: model.pt must still say so, not leave it to config.json's N.
    rng = np.random.default_rng(0)
    m, h, n, k, d = 4, 3, 2, 2, 5
    demos = Demonstrations.from_arrays(rng.normal(size=(m, h + 1, n, d)).astype(np.float32),
                                       rng.normal(size=(m, h, n, 2)).astype(np.float32),
                                       rng.normal(size=(m, h, k, 2)).astype(np.float32),
                                       positions=rng.normal(size=(m, h + 1, n, 2)) if positions else None)
    cfg = small(iterations=2)
    result = train(demos, cfg, run_dir=tmp_path / "run")
    run = load_run(tmp_path / "run")
    assert run.model.spec == result.model.spec and run.model.in_dim == d + 2
    trained = inferred_assignment(result.scorer, cfg, demos.unlabeled(), run.method_state)  # EM's decoder
    np.testing.assert_array_equal(infer(tmp_path / "run", demos), trained)


def test_lga_recovers_the_assignment_of_mpe2_discrete_spread(tmp_path: Path):
    from lga.data.record import record
    from lga.data.spread import SpreadController, agent_positions, landmarks, make_env

    env = make_env()
    ctl = SpreadController(env)
    demos = record(env, ctl, landmarks, 60, seed=0, positions_fn=agent_positions,
                   assignments_fn=ctl.assignments)
    cfg = small(iterations=6)
    result = train(demos, cfg, run_dir=tmp_path / "run")
    lam = inferred_assignment(result.model, cfg, demos.unlabeled())
    assert assignment_accuracy(lam, demos.hidden_assignments)["acc_step"] >= 0.95
    run = load_run(tmp_path / "run")  # model.pt describes its categorical decoder
    assert run.model.spec.n_actions == 5
    x = Inputs(torch.zeros(2, 18), None, torch.ones(2, 2))
    assert torch.equal(run.model.logits(x), result.model.logits(x))


def test_padded_steps_add_nothing():
    """Episodes of different lengths: the padding scores zero and is no M-step row."""
    full = planted(6, image=False)
    lengths = np.array([10, 4, 7, 10, 2, 9])
    cut = {k: v.copy() for k, v in full.arrays().items()}
    for m, length in enumerate(lengths):
        for key in ("observations", "positions", "goals"):
            cut[key][m, length + 1:] = 0
        for key in ("actions", "assignments"):
            cut[key][m, length:] = 0
    ragged = Demonstrations.from_arrays(cut["observations"], cut["actions"], cut["goals"],
                                        assignments=cut["assignments"], positions=cut["positions"],
                                        lengths=lengths)
    data = TrainingData.from_demonstrations(ragged)
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(ragged), ModelConfig(hidden=16))
    log_lik = log_likelihood(model, data).view(6, 10, 2, 3)
    real = torch.from_numpy(ragged.step_mask())
    assert (log_lik[~real] == 0).all() and (log_lik[real] != 0).all()
    a = train(ragged, small("hard-em", iterations=2)).model
    padding = 5 * ~ragged.step_mask()[..., None, None]
    bad = replace(ragged, actions=(ragged.actions + padding).astype(np.float32))
    b = train(bad, small("hard-em", iterations=2)).model  # different padding, same real steps
    pairs = zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    assert all(torch.equal(p, q) for p, q in pairs)


def discrete_planted(m: int) -> Demonstrations:
    """planted's agents with the action the direction to the own goal rounded to one of five."""
    d = planted(m, image=False)
    directions = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    acts = (d.actions[..., :2] @ directions[1:].T).argmax(-1) + 1  # [M, H, N]
    return Demonstrations.from_arrays(d.observations, acts, d.goals, assignments=d.hidden_assignments,
                                      positions=d.positions, n_actions=5)


@pytest.mark.parametrize("method", ["bc", "oracle", "oracle-nll", "lga", "hard-em", "hard-em-viterbi"])
@pytest.mark.parametrize("kind", ["discrete", "image"])
def test_every_method_trains_on_every_decoder(method: str, kind: str):
    demos = discrete_planted(6) if kind == "discrete" else planted(6, image=True)
    cfg = replace(small(method, iterations=3), steps_per_iteration=5, model=ModelConfig(hidden=16))
    result = train(demos, cfg)
    # the final fit at every size needs lga's commitment chain: vector observations with positions
    pursuit = method == "lga" and kind == "discrete"
    assert len(result.metrics) == 3 + pursuit
    assert all(np.isfinite(r["objective"]) for r in result.metrics)
    lam = inferred_assignment(result.model, cfg, demos if method in ORACLES else demos.unlabeled())
    assert lam.shape == (6, 10, 2, 3) and np.allclose(lam.sum(-1), 1, atol=1e-5)
