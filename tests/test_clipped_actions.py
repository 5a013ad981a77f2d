"""Clipped actions: the censored Gaussian against SciPy's normal distribution, saturated
actions that no longer tell goals apart, the clipped mean action, and bounds read off the data."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.stats import norm

from lga.config import ModelConfig, preset_config
from lga.data.clipping import clipping_bounds
from lga.data.generate import generate_demonstrations
from lga.models import DecoderSpec, GaussianPolicy, Inputs

# dimension 0 clipped on both sides at +-1, dimension 1 only above, at 2
SPEC = DecoderSpec(obs_shape=(3,), goal_dim=2, action_dim=2, clipped=((-1.0, 1.0), (None, 2.0)))


def raw_outputs(mu: list[list[float]], std: float) -> torch.Tensor:
    """Raw decoder outputs [R, 4] of means `mu` [R, 2] and every std `std` (min_std added back)."""
    mu_t = torch.tensor(mu, dtype=torch.float64)
    raw_std = torch.full_like(mu_t, std - ModelConfig().min_std)
    return torch.cat([mu_t, torch.log(torch.expm1(raw_std))], dim=-1)  # softplus^-1


def test_an_action_on_a_bound_scores_the_normal_cdf_beyond_it_and_the_density_inside():
    model = GaussianPolicy(SPEC).double()
    mu = [[0.3, 1.5], [0.8, 2.4], [-0.2, -3.0], [1.7, 0.0]]
    action = torch.tensor([[1.0, 1.1], [-1.0, 2.0], [0.5, 2.0], [1.0, -7.0]], dtype=torch.float64)
    got = model.log_prob_raw(raw_outputs(mu, 0.4), action)
    m, a = np.array(mu), action.numpy()
    per_dim = norm.logpdf(a, m, 0.4)
    per_dim[:, 0] = np.where(a[:, 0] >= 1.0, norm.logcdf((m[:, 0] - 1.0) / 0.4), per_dim[:, 0])
    per_dim[:, 0] = np.where(a[:, 0] <= -1.0, norm.logcdf((-1.0 - m[:, 0]) / 0.4), per_dim[:, 0])
    per_dim[:, 1] = np.where(a[:, 1] >= 2.0, norm.logcdf((m[:, 1] - 2.0) / 0.4), per_dim[:, 1])
    np.testing.assert_allclose(got.numpy(), per_dim.sum(-1), rtol=1e-12)


def test_saturated_actions_no_longer_tell_two_goals_in_one_direction_apart():
    """Two goals both far to the right: the expert's clipped action +1 is what either gives. The
    plain density prefers the goal whose mean is nearer the bound by 187.5 nats; censored, the
    two differ by the chance of not reaching the bound, under 1e-6."""
    action = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    out = raw_outputs([[3.0, 0.0], [1.5, 0.0]], 0.1)  # the two goals' means
    censored = GaussianPolicy(SPEC).double().log_prob_raw(out, action)
    plain = GaussianPolicy(SPEC, ModelConfig(censored=False)).double().log_prob_raw(out, action)
    assert abs(float(censored[0] - censored[1])) < 1e-6
    assert float(plain[1] - plain[0]) == pytest.approx(187.5)


def test_the_mean_action_is_clipped_to_the_data_bounds_and_only_where_censored():
    model = GaussianPolicy(SPEC)
    with torch.no_grad():
        model.net[-1].weight.zero_()
        model.net[-1].bias.copy_(torch.tensor([4.0, 5.0, 0.0, 0.0]))
    x = Inputs(torch.zeros(1, 3), None, torch.zeros(1, 2))
    assert model.mean_action(x).tolist() == [[1.0, 2.0]]
    plain = GaussianPolicy(SPEC, preset_config("lga", "paper").model)  # the paper's Gaussian
    plain.load_state_dict(model.state_dict())
    assert plain.mean_action(x).tolist() == [[4.0, 5.0]]


def test_bounds_are_read_off_the_data_and_survive_a_json_round_trip():
    demos = generate_demonstrations(4, seed=3)  # lga's expert clips at +-1
    assert clipping_bounds(demos) == ((-1.0, 1.0), (-1.0, 1.0))
    spec = DecoderSpec.from_demonstrations(demos)
    assert DecoderSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    # the same actions, continuous (tiny noise): no bound; rounded to 0.05: still none, every
    # value inside is held often too; clipped at 0.5 above in dimension 1: that bound alone
    rng = np.random.default_rng(0)
    smooth = (demos.actions + rng.normal(0, 1e-3, demos.actions.shape)).astype(np.float32)
    assert clipping_bounds(replace(demos, actions=smooth)) == ()
    assert clipping_bounds(replace(demos, actions=np.round(smooth * 20) / 20)) == ()
    capped = smooth.copy()
    capped[..., 1] = np.minimum(capped[..., 1], 0.5)
    assert clipping_bounds(replace(demos, actions=capped)) == ((None, None), (None, 0.5))
