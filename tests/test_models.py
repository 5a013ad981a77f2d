"""The Gaussian decoder: its log-density, the variance floor, and full covariance."""

from __future__ import annotations

import math

import torch

from lga.config import ModelConfig
from lga.models import GaussianPolicy


def test_diagonal_log_prob_is_the_gaussian_density_with_floored_std():
    torch.manual_seed(0)
    model = GaussianPolicy(10, ModelConfig(hidden=16, min_std=0.05))
    x, a = torch.randn(7, 10), torch.randn(7, 2)
    mu, tril = model(x)
    std = torch.diagonal(tril, dim1=-2, dim2=-1)
    assert (std >= 0.05).all()
    expected = (-0.5 * ((a - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    assert torch.allclose(model.log_prob(x, a), expected, atol=1e-5)


def test_variance_floor_bounds_the_likelihood():
    model = GaussianPolicy(10, ModelConfig(hidden=16, min_std=0.1))
    with torch.no_grad():
        model.net[-1].bias[2:] = -50.0  # drive softplus(raw std) to zero
        model.net[-1].weight.zero_()
    x = torch.randn(3, 10)
    mu, _ = model(x)
    peak = model.log_prob(x, mu)
    assert torch.allclose(peak, torch.full((3,), -2 * math.log(0.1) - math.log(2 * math.pi)))


def test_full_covariance_matches_multivariate_normal_and_trains():
    torch.manual_seed(1)
    model = GaussianPolicy(10, ModelConfig(hidden=16, covariance="full"))
    x, a = torch.randn(5, 10), torch.randn(5, 2)
    mu, tril = model(x)
    assert (tril[:, 1, 0] != 0).all() and (tril[:, 0, 1] == 0).all()
    cov = tril @ tril.transpose(-1, -2)
    ref = torch.distributions.MultivariateNormal(mu, covariance_matrix=cov).log_prob(a)
    assert torch.allclose(model.log_prob(x, a), ref, atol=1e-4)
    loss = -model.log_prob(x, a).mean()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
