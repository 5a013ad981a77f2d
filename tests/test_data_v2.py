"""Dataset format 2: any observation shape, discrete actions, goals of any dimension, positions,
terminations / truncations, episodes of different lengths; format-1 files load and train exactly
as before."""

from __future__ import annotations

import json
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lga.config import EnvConfig, ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.data.generate import CHUNK, chunk_seeds, generate_demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.physics import observe
from lga.env.rollout import rollout_stepwise
from lga.errors import InputError
from lga.trainer import train

DATA = Path(__file__).parent / "data"


def weights(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()]).double()


def reference_config(method: str):
    """The configuration the reference was trained with: the default preset of its day, which
    later defaults do not change (posterior tied over the episode, no epoch cap, the decoder's
    own likelihood in the E-step, a Gaussian not censored at clipped actions)."""
    return replace(preset_config(method), iterations=3, max_iterations=None, steps_per_iteration=20,
                   posterior="episode", one_goal_per_agent=True, step_epochs=None, outlier_rate=0.0,
                   uncommitted=False, switch_prior=0.0, model=ModelConfig(hidden=32, censored=False))


# ----------------------------------------------------------------------------- format 1


def test_format1_file_loads_with_its_checksum_and_a_note():
    ref = json.loads((DATA / "v1_seed7_reference.json").read_text())
    demos = Demonstrations.load(DATA / "v1_seed7.npz")
    assert demos.version == 1 and demos.observations.shape == (24, 25, 3, 8)
    assert checksum(demos.arrays()) == ref["sha256"]
    assert checksum(demos.unlabeled().arrays()) == ref["sha256_unlabeled"]
    assert "final observation" in demos.note() and "format-1" in demos.summary()
    np.testing.assert_array_equal(demos.step_positions(), demos.observations[..., 2:4])


@pytest.mark.parametrize("method", ["lga", "bc", "oracle", "hard-em"])
def test_format1_file_trains_exactly_as_the_format1_code_did(method: str):
    """The reference numbers were written by the format-1 code (tests/data/make_v1_reference.py),
    on another CPU: its vector units round float32 matmuls differently, and the EM methods'
    E-step now scores through the split first layer (lga.models.score_goals), so the numbers
    agree to float rounding, not to the bit."""
    ref = json.loads((DATA / "v1_seed7_reference.json").read_text())[method]
    result = train(Demonstrations.load(DATA / "v1_seed7.npz"), reference_config(method))
    objective = [m["objective"] for m in result.metrics]
    w = weights(result.model)
    got = [float(w.sum()), float(w.abs().sum())]
    assert objective == pytest.approx(ref["objective"], rel=1e-5)
    assert got == pytest.approx([ref["weights_sum"], ref["weights_abs"]], rel=1e-5)


# ------------------------------------------------------------------------------ generated


def test_generated_data_is_format2_with_the_final_state():
    demos = generate_demonstrations(6, seed=2)
    assert demos.version == 2 and demos.observations.shape == (6, 26, 3, 8)
    assert demos.goals.shape == (6, 26, 3, 2) and demos.positions.shape == (6, 26, 3, 2)
    np.testing.assert_array_equal(demos.positions, demos.observations[..., 2:4])
    assert not demos.terminations.any() and demos.truncations[:, -1].all()
    assert not demos.truncations[:, :-1].any()
    # The final observation is what the env's step API returns after the last step.
    env = NavEnv(EnvConfig(), batch_size=CHUNK)
    ref = rollout_stepwise(env, PDExpert(), seed=chunk_seeds(2, 1)[0], noise=0.1)
    np.testing.assert_array_equal(demos.observations[:, :25], ref.observations[:6].numpy())
    # (the stepwise rollout's own last step returned this observation; reproduce it from the state)
    final = observe(env.state.pos, env.state.vel)[:6].numpy()
    np.testing.assert_array_equal(demos.observations[:, 25], final)
    np.testing.assert_array_equal(demos.goals[:, 25], env.state.goals[:6].numpy())


def format1_view(demos: Demonstrations) -> Demonstrations:
    """The same episodes as format 1 held them: the H observations actions were taken on."""
    return Demonstrations.from_arrays(demos.step_observations(), demos.actions, demos.step_goals(),
                                      assignments=demos.hidden_assignments, rewards=demos.rewards)


def test_generated_format2_trains_exactly_as_its_format1_view():
    demos = generate_demonstrations(16, seed=9)
    v1 = format1_view(demos)
    assert v1.version == 1
    a = train(demos, reference_config("lga"))
    b = train(v1, reference_config("lga"))
    assert torch.equal(weights(a.model), weights(b.model))
    assert checksum(v1.arrays()) != checksum(demos.arrays())


def test_a_format1_dataset_is_read_but_never_written(tmp_path: Path):
    v1 = Demonstrations.load(DATA / "v1_seed7.npz")
    with pytest.raises(InputError, match="no longer writes"):
        v1.save(tmp_path / "again.npz")
    assert not (tmp_path / "again.npz").exists()


# ------------------------------------------------------------------------------ round trip


def arrays2(m=3, h=4, n=2, k=3, obs_shape=(5,), g=3, seed=0):
    rng = np.random.default_rng(seed)
    return dict(observations=rng.normal(size=(m, h + 1, n, *obs_shape)).astype(np.float32),
                actions=rng.normal(size=(m, h, n, 2)).astype(np.float32),
                goals=rng.normal(size=(m, h + 1, k, g)).astype(np.float32))


def round_trip(tmp_path: Path, demos: Demonstrations) -> Demonstrations:
    back = Demonstrations.load(demos.save(tmp_path / "d.npz"))
    assert back.version == demos.version and back.n_actions == demos.n_actions
    assert back.arrays().keys() == demos.arrays().keys()
    for name, arr in demos.arrays().items():
        np.testing.assert_array_equal(back.arrays()[name], arr)
        assert back.arrays()[name].dtype == arr.dtype
    assert checksum(back.arrays()) == checksum(demos.arrays())
    assert back.save(tmp_path / "e.npz").read_bytes() == (tmp_path / "d.npz").read_bytes()
    return back


def test_round_trip_every_optional_array(tmp_path: Path):
    a = arrays2()
    rng = np.random.default_rng(1)
    lengths = np.array([4, 2, 3])
    trunc = np.zeros((3, 4, 2), bool)
    trunc[np.arange(3), lengths - 1] = True
    trunc[0, 3, 1] = False
    term = np.zeros((3, 4, 2), bool)
    term[0, 3, 1] = True
    demos = Demonstrations.from_arrays(
        **a, positions=rng.normal(size=(3, 5, 2, 3)), features=rng.normal(size=(3, 5, 2, 2)),
        lengths=lengths, terminations=term, truncations=trunc, rewards=rng.normal(size=(3, 4, 2)),
        assignments=rng.integers(0, 3, size=(3, 4, 2)), metadata={"source": {"lab": "x"}})
    back = round_trip(tmp_path, demos)
    assert back.metadata["source"] == {"lab": "x"}
    np.testing.assert_array_equal(back.step_mask(), [[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]])
    sub = back.subset(2, start=1)
    np.testing.assert_array_equal(sub.lengths, [2, 3])
    np.testing.assert_array_equal(sub.features, back.features[1:])
    assert sub.unlabeled().hidden_assignments is None


def test_round_trip_discrete_actions_and_images(tmp_path: Path):
    rng = np.random.default_rng(2)
    images = rng.integers(0, 256, size=(2, 6, 3, 1, 8, 8), dtype=np.uint8)
    demos = Demonstrations.from_arrays(images, rng.integers(0, 5, size=(2, 5, 3)),
                                       rng.normal(size=(2, 5, 3, 2)), n_actions=5)
    back = round_trip(tmp_path, demos)
    assert back.discrete and back.obs_shape == (1, 8, 8) and back.observations.dtype == np.uint8
    assert "discrete actions (5)" in back.summary()
    assert back.step_positions() is None and back.goals.shape[1] == 5  # goals of H steps


def test_absolute_goals_without_positions():
    demos = Demonstrations.from_arrays(**arrays2())
    assert demos.step_positions() is None and "absolute goal" in demos.summary()


# ------------------------------------------------------------------------------ refusals


def _discrete(a):
    a["actions"] = np.zeros(a["actions"].shape[:3], dtype=np.int64)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.update(observations=a["observations"][:, :3]), r"expected \[M, H\+1, N, ...\] = \[3, 5, 2"),
    (lambda a: a.update(goals=a["goals"][:, :3]), r"goals: shape .* expected \[3, 4 or 5, K, G\]"),
    (lambda a: a.update(positions=np.zeros((3, 5, 2, 2))), r"positions: shape .* in the goals' coordinates"),
    (lambda a: a.update(features=np.zeros((3, 4, 2, 1))), r"features: shape \(3, 4, 2, 1\)"),
    (lambda a: a.update(lengths=np.array([4, 0, 2])), r"lengths: .* \[1, H=4\]"),
    (lambda a: a.update(lengths=np.array([4.0, 1.0, 2.0])), "lengths: expected integer step counts"),
    (lambda a: a.update(lengths=np.array([4, 2])), r"lengths: shape \(2,\)"),
    (lambda a: a.update(terminations=np.ones((3, 4, 2), bool)), "agent 0 of episode 0 ends at step 0"),
    (lambda a: a.update(terminations=np.zeros((3, 4, 2), np.int8)), "terminations: expected booleans"),
    (lambda a: a.update(truncations=np.zeros((3, 4, 2), bool)), "neither terminates nor is truncated"),
    (lambda a: a.update(lengths=np.array([4, 2, 3]), truncations=np.eye(4, dtype=bool)[[3, 3, 3]][..., None]
                        .repeat(2, 2)), "past its length"),
    (_discrete, "n_actions: discrete actions need"),
    (lambda a: (_discrete(a), a.update(n_actions=0)), r"n_actions=0: must lie in \[1"),
    (lambda a: (_discrete(a), a.update(n_actions=True)), "n_actions: discrete actions need"),
    (lambda a: (_discrete(a), a["actions"].__setitem__((0, 0, 0), 5), a.update(n_actions=5)),
     r"discrete action indices must lie in \[0, 5\)"),
    (lambda a: a.update(n_actions=5), "given for continuous actions"),
    (lambda a: a.update(actions=a["actions"][..., 0]), r"actions: expected continuous \[M, H, N, A\]"),
    (lambda a: a.update(observations=a["observations"].astype(np.int32)), "floating-point values or uint8"),
    (lambda a: a.update(observations=a["observations"][:, :4], positions=np.zeros((3, 5, 2, 3))),
     "positions need format 2"),
    (lambda a: a.update(observations=a["observations"][:, :4]), "format 1, lga's own layout"),
    (lambda a: a["goals"].__setitem__((0, 4, 0, 2), np.nan), "goals: contains NaN"),
])
def test_format2_refusals_name_the_field(change, message):
    a = arrays2()
    change(a)
    with pytest.raises(InputError, match=message):
        Demonstrations.from_arrays(**a)


def test_unknown_format_version_is_refused(tmp_path: Path):
    path = generate_demonstrations(3, seed=1).save(tmp_path / "d.npz")
    with zipfile.ZipFile(path) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(entries["metadata.json"])
    meta["format_version"] = 3
    entries["metadata.json"] = json.dumps(meta).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    with pytest.raises(InputError, match="format_version 3, this lga reads 1 and 2"):
        Demonstrations.load(path)


def test_a_format1_grid_dataset_is_refused(tmp_path: Path):
    from lga.experiments.grid import GridConfig, dataset_path, seed_dataset

    grid = GridConfig()
    path = dataset_path(tmp_path, 0, grid)
    path.parent.mkdir(parents=True)
    shutil.copy(DATA / "v1_seed7.npz", path)
    with pytest.raises(InputError, match="format-1"):
        seed_dataset(tmp_path, grid, "static", 0, 30)
    assert seed_dataset(tmp_path / "new", grid, "static", 0, 3).version == 2


def test_padding_is_zeroed_so_equal_data_has_equal_checksums():
    a = arrays2()
    lengths = np.array([4, 2, 3])
    clean = Demonstrations.from_arrays(**a, lengths=lengths)
    noisy = {k: v.copy() for k, v in a.items()}
    noisy["observations"][1, 3:] = 7.0  # beyond the final observation of episode 1 (step 2)
    noisy["actions"][2, 3] = 5.0
    noisy["goals"][1, 4] = -1.0
    other = Demonstrations.from_arrays(**noisy, lengths=lengths)
    assert checksum(other.arrays()) == checksum(clean.arrays())
    np.testing.assert_array_equal(other.observations[1, 2], a["observations"][1, 2])  # kept
    assert noisy["observations"][1, 3, 0, 0] == 7.0  # the caller's arrays are not changed
