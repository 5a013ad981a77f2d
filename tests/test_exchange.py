"""Export and import: Minari round trips to an identical Demonstrations; the flat per-agent export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lga.cli.main import main
from lga.data.dataset import Demonstrations
from lga.data.exchange import from_minari, per_agent_trajectories, save_flat, to_minari
from lga.data.format import checksum
from lga.data.generate import generate_demonstrations
from lga.errors import InputError

minari = pytest.importorskip("minari")  # the optional extra: make venv installs it, CI tests it


def same(a: Demonstrations, b: Demonstrations) -> None:
    assert checksum(a.arrays()) == checksum(b.arrays())
    assert a.arrays().keys() == b.arrays().keys() and a.metadata == b.metadata
    assert (a.version, a.n_actions) == (b.version, b.n_actions)


def ragged_discrete_images() -> Demonstrations:
    rng = np.random.default_rng(4)
    m, h, n, k = 3, 5, 2, 3
    lengths = np.array([5, 2, 4])
    term = np.zeros((m, h, n), bool)
    term[1, 1] = True
    return Demonstrations.from_arrays(
        rng.integers(0, 256, size=(m, h + 1, n, 1, 6, 6), dtype=np.uint8), rng.integers(0, 4, size=(m, h, n)),
        rng.normal(size=(m, h, k, 3)), features=rng.normal(size=(m, h + 1, n, 2)), lengths=lengths,
        terminations=term, n_actions=4, metadata={"source": {"lab": "x"}},
        assignments=np.stack([[rng.permutation(k)[:n] for _ in range(h)] for _ in range(m)]))  # z per step


def test_minari_round_trip_of_generated_data(tmp_path: Path):
    demos = generate_demonstrations(6, seed=1)
    to_minari(demos, "lga/nav/expert-v0", root=tmp_path)
    with pytest.MonkeyPatch.context() as mp:  # what a user does: minari.load_dataset on its own
        mp.setenv("MINARI_DATASETS_PATH", str(tmp_path))
        loaded = minari.load_dataset("lga/nav/expert-v0")
        assert loaded.total_episodes == 6 and loaded.total_steps == 6 * 25
        ep = next(loaded.iterate_episodes())
        assert ep.observations["agent_0"].shape == (26, 8) and ep.actions["agent_2"].shape == (25, 2)
        np.testing.assert_allclose(ep.rewards, demos.rewards[0].sum(-1), rtol=1e-6)
    same(from_minari("lga/nav/expert-v0", root=tmp_path), demos)


def test_minari_round_trip_of_discrete_ragged_images_with_features(tmp_path: Path):
    demos = ragged_discrete_images()
    to_minari(demos, "mine-v1", root=tmp_path)
    back = from_minari("mine-v1", root=tmp_path)
    same(back, demos)
    assert back.observations.dtype == np.uint8 and back.goals.shape[1] == 5  # goals of H steps
    with pytest.raises(InputError, match="exists; pass --force"):
        to_minari(demos, "mine-v1", root=tmp_path)
    to_minari(demos.subset(2), "mine-v1", root=tmp_path, force=True)
    assert from_minari("mine-v1", root=tmp_path).n_episodes == 2


def test_the_observed_flags_travel_through_minari_and_the_flat_export(tmp_path: Path):
    demos = ragged_discrete_images()
    rng = np.random.default_rng(5)
    present = rng.random((3, 5, 2)) > 0.4
    present[np.arange(5)[None, :] >= demos.lengths[:, None]] = False  # none past an episode's end
    demos = Demonstrations.from_arrays(**{**demos.arrays(), "present": present},  # type: ignore[arg-type]
                                       metadata=demos.metadata, n_actions=4)
    to_minari(demos, "seen-v0", root=tmp_path)
    back = from_minari("seen-v0", root=tmp_path)
    assert back.present is not None and np.array_equal(back.present, present)
    same(back, demos)
    flat = np.load(save_flat(demos, tmp_path / "flat.npz"))
    np.testing.assert_array_equal(flat["present"][1 * 2 + 1, :2], present[1, :2, 1])
    assert not flat["present"][2:4, 2:].any()  # padding is unseen


def test_format1_and_missing_datasets_are_refused(tmp_path: Path):
    with pytest.raises(InputError, match="format-1 dataset has no final observation"):
        to_minari(Demonstrations.load(Path(__file__).parent / "data" / "v1_seed7.npz"), "x-v0", root=tmp_path)
    with pytest.raises(InputError, match="no such Minari dataset"):
        from_minari("nothing-v0", root=tmp_path)


def test_flat_per_agent_trajectories(tmp_path: Path):
    demos = ragged_discrete_images()
    trajectories = per_agent_trajectories(demos)
    assert len(trajectories) == 6
    t = trajectories[1 * 2 + 1]  # episode 1, agent 1: two steps, ended in a terminal state
    assert t["obs"].shape == (3, 1, 6, 6) and t["acts"].shape == (2,) and t["terminal"]
    np.testing.assert_array_equal(t["obs"], demos.observations[1, :3, 1])
    assert not trajectories[0]["terminal"] and "assignments" not in t
    flat = np.load(save_flat(demos, tmp_path / "flat.npz"))
    np.testing.assert_array_equal(flat["lengths"], [5, 5, 2, 2, 4, 4])
    np.testing.assert_array_equal(flat["acts"][3, :2], t["acts"])


def test_cli_export_and_import(tmp_path: Path, capsys):
    data = generate_demonstrations(4, seed=2).save(tmp_path / "d.npz")
    root = str(tmp_path / "minari")
    export = ["export", str(data), "--to", "minari", "--dataset-id", "lga/d-v0", "--minari-root", root]
    assert main(export) == 0
    assert main(["import", "lga/d-v0", "--from", "minari", "--minari-root", root,
                 "--out", str(tmp_path / "back.npz")]) == 0
    same(Demonstrations.load(tmp_path / "back.npz"), Demonstrations.load(data))
    assert main(["export", str(data), "--to", "flat", "--out", str(tmp_path / "flat.npz")]) == 0
    assert np.load(tmp_path / "flat.npz")["obs"].shape == (12, 26, 8)
    capsys.readouterr()
    assert main(export) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["export", str(data), "--to", "flat"]) == 2
    assert "--out" in capsys.readouterr().err
