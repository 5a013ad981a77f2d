"""The optional agent-presence mask: a dataset without it is what it was; a masked agent-step
carries no evidence (log-likelihood 0 for every goal) and no M-step row, so whatever its
placeholder observation and action hold changes nothing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from lga.config import TrainConfig
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.errors import InputError
from lga.m_step import flat_adam, m_step
from lga.methods.base import TrainingData, log_likelihood
from lga.methods.lga import LatentGoalAllocation
from lga.models import DecoderSpec, GaussianPolicy


def _arrays(seed: int = 0, m: int = 3, h: int = 6, n: int = 3, k: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"observations": rng.normal(size=(m, h + 1, n, 5)).astype(np.float32),
            "actions": rng.normal(size=(m, h, n, 2)).astype(np.float32),
            "goals": rng.normal(size=(m, h, k, 2)).astype(np.float32),
            "positions": rng.normal(size=(m, h + 1, n, 2)).astype(np.float32)}


def _present(m: int = 3, h: int = 6, n: int = 3) -> np.ndarray:
    present = np.ones((m, h, n), dtype=bool)
    present[0, 2, 1] = present[1, 0, 0] = present[2, 3:, 2] = False
    return present


def test_a_dataset_without_presence_saves_and_checksums_as_before(tmp_path):
    arrays = _arrays()
    demos = Demonstrations.from_arrays(**arrays)
    assert demos.present is None and demos.agent_mask() is None
    assert "present" not in demos.arrays()
    path = demos.save(tmp_path / "d.npz")
    assert checksum(Demonstrations.load(path).arrays()) == checksum(demos.arrays())
    with_mask = Demonstrations.from_arrays(**arrays, present=_present())
    back = Demonstrations.load(with_mask.save(tmp_path / "m.npz"))
    assert np.array_equal(back.present, _present())
    assert checksum(back.arrays()) == checksum(with_mask.arrays()) != checksum(demos.arrays())


def test_a_bad_presence_mask_is_refused_in_one_line():
    with pytest.raises(InputError, match="present: expected booleans"):
        Demonstrations.from_arrays(**_arrays(), present=_present().astype(np.int64))
    with pytest.raises(InputError, match=r"present: shape"):
        Demonstrations.from_arrays(**_arrays(), present=_present()[:, :-1])


def _model(demos: Demonstrations) -> GaussianPolicy:
    torch.manual_seed(0)
    return GaussianPolicy(DecoderSpec.from_demonstrations(demos), TrainConfig().model)


def _garbage(arrays: dict[str, np.ndarray], present: np.ndarray) -> dict[str, np.ndarray]:
    """The same arrays with other values wherever the agent-step is masked."""
    out = {k: v.copy() for k, v in arrays.items()}
    hidden = ~present
    out["actions"][hidden] = 7.0
    out["observations"][:, :-1][hidden] = -3.0
    out["positions"][:, :-1][hidden] = 11.0
    return out


@pytest.mark.parametrize("committing", [False, True], ids=["default", "commitment"])
def test_masking_an_agent_step_removes_exactly_its_evidence(committing):
    arrays, present = _arrays(), _present()
    demos = Demonstrations.from_arrays(**arrays, present=present)
    model = _model(demos)
    masked = log_likelihood(model, TrainingData.from_demonstrations(demos))  # [T, N, K]
    full = log_likelihood(model, TrainingData.from_demonstrations(Demonstrations.from_arrays(**arrays)))
    keep = torch.from_numpy(present).flatten(0, 1)[..., None]  # [T, N, 1]
    assert torch.equal(masked, torch.where(keep, full, torch.zeros_like(full)))
    assert not torch.equal(masked, full)
    # the chain E-step on the masked data is the E-step on the full log-likelihoods with those
    # rows removed (zeroed), whatever the masked placeholders hold
    cfg = TrainConfig(outlier_rate=0.05, commitment=committing)  # its hindsight goals read later positions
    lga = LatentGoalAllocation.from_config(cfg, demos)
    assert lga.committing == committing
    other = Demonstrations.from_arrays(**_garbage(arrays, present), present=present)
    lam = lga.posterior(model, TrainingData.from_demonstrations(demos))[0]
    lam_garbage = lga.posterior(model, TrainingData.from_demonstrations(other))[0]
    assert torch.equal(lam, lam_garbage)
    lam_full = lga.posterior(model, TrainingData.from_demonstrations(Demonstrations.from_arrays(**arrays)))[0]
    assert not torch.allclose(lam, lam_full)


def test_a_masked_agent_step_is_no_m_step_row():
    arrays, present = _arrays(), _present()
    cfg = TrainConfig(steps_per_iteration=5, batch_size=8)
    results = []
    for values in (arrays, _garbage(arrays, present)):
        demos = Demonstrations.from_arrays(**values, present=present)
        data = TrainingData.from_demonstrations(demos)
        model = _model(demos)
        t, n, k = data.shape
        m_step(model, flat_adam(model, cfg.lr), torch.full((t, n, k), 1.0 / k), data, "nll", cfg,
               torch.Generator().manual_seed(0))
        results.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
    # without the mask the placeholders would be rows: a different fit
    demos = Demonstrations.from_arrays(**_garbage(arrays, present))
    data = replace(TrainingData.from_demonstrations(demos), present=None)
    model = _model(demos)
    t, n, k = data.shape
    m_step(model, flat_adam(model, cfg.lr), torch.full((t, n, k), 1.0 / k), data, "nll", cfg,
           torch.Generator().manual_seed(0))
    assert torch.equal(results[0], results[1])
    assert not torch.equal(results[0], torch.cat([p.detach().flatten() for p in model.parameters()]))


def test_candidate_goals_ignore_where_unseen_agents_are_said_to_be():
    # 10 goals, 2 candidates per (episode, agent): every unseen agent-step's placeholder position
    # is moved onto goal 9 of its step, which changes nothing while the mask is read
    arrays, present = _arrays(k=10), _present()
    moved = {key: v.copy() for key, v in arrays.items()}
    on_goal_9 = np.repeat(arrays["goals"][:, :, 9][:, :, None], 3, axis=2)  # [M, H, N, 2]
    moved["positions"][:, :-1][~present] = on_goal_9[~present]

    def candidates(values: dict[str, np.ndarray], mask: np.ndarray | None) -> torch.Tensor:
        demos = Demonstrations.from_arrays(**values, present=mask)
        out = TrainingData.from_demonstrations(demos, candidates=2).candidates
        assert out is not None
        return out

    assert torch.equal(candidates(arrays, present), candidates(moved, present))
    assert not torch.equal(candidates(arrays, None), candidates(moved, None))  # unmasked, they count
