"""mpe2 1.2.0's simple_spread_v4 through `lga record` (issue 17, item 20): its partial
observability records fixed-size observations (unobserved entities zero) that lga trains on,
success on the last cycle is a termination, and `--env simple_spread_v3` records the same bytes
on mpe2 1.2.0 (v4 at v3's settings) as on mpe2 1.1.1's own v3.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mpe2_reference
import numpy as np
import pytest

from lga.cli.main import main
from lga.data.dataset import Demonstrations
from lga.data.format import checksum

V3_PATH = Path(sys.prefix) / mpe2_reference.MPE2_V3
TINY = ["--iterations", "2", "--max-iterations", "none", "--steps-per-iteration", "10", "--hidden", "8",
        "--batch-size", "64", "--quiet"]


def test_partial_observability_records_masked_observations_that_train(tmp_path: Path, capsys):
    out = tmp_path / "po.npz"
    assert main(["record", "--env", "simple_spread_v4", "--episodes", "4", "--radius", "0.6", "--knn-mode",
                 "masked", "--out", str(out), "--quiet"]) == 0
    d = Demonstrations.load(out)
    n = d.n_agents
    shape = (*d.observations.shape[:3], n, 2)
    landmark_slots = d.observations[..., 4:4 + 2 * n].reshape(shape)  # [M, H+1, N, K, 2]
    rel = d.goals[:, :, None] - d.positions[:, :, :, None]  # [M, H+1, N, K, 2]: landmark k from agent i
    seen = np.linalg.norm(rel, axis=-1) <= 0.6
    assert 0.1 < seen.mean() < 0.9  # both kinds occur
    np.testing.assert_allclose(landmark_slots[seen], rel[seen], atol=1e-5)  # its own slot, in view
    assert (landmark_slots[~seen] == 0).all()  # out of view: zeros, the slot kept
    assert d.metadata["mpe2"] == {"env": "simple_spread_v4", "mpe2": "1.2.0",
                                  "options": {"radius": 0.6, "knn_mode": "masked"}}
    assert main(["train", "--method", "lga", "--data", str(out), "--out", str(tmp_path / "run"), *TINY]) == 0
    assert main(["infer", str(tmp_path / "run"), "--data", str(out), "--out", str(tmp_path / "lam.npz")]) == 0


def test_compact_neighbours_and_success_endings(tmp_path: Path, capsys):
    out = tmp_path / "knn.npz"
    assert main(["record", "--env", "simple_spread_v4", "--episodes", "6", "--landmark-neighbors", "2",
                 "--agent-neighbors", "1", "--terminate-on-success", "--out", str(out), "--quiet"]) == 0
    d = Demonstrations.load(out)
    assert d.obs_shape == (4 + 2 * 2 + 2 * 1 + 2 * 1,)  # own, 2 landmarks, 1 agent, 1 agent's comm
    ended = d.lengths < d.horizon
    assert ended.any() and (d.lengths == d.horizon).any()
    for m in range(d.n_episodes):
        last = d.lengths[m] - 1
        # success ends an episode by termination (v4: also on the last cycle), never by truncation
        assert d.terminations[m, last].all() == (not d.truncations[m, last].any())
    assert d.terminations[ended].any()
    assert main(["train", "--method", "lga", "--data", str(out), "--out", str(tmp_path / "run"), *TINY]) == 0


def test_v3_records_the_same_bytes_on_mpe2_1_2_0_as_on_1_1_1(tmp_path: Path):
    assert V3_PATH.is_dir(), f"{V3_PATH}: mpe2 1.1.1 is missing; `make venv` installs it there"
    argv = ["record", "--env", "simple_spread_v3", "--episodes", "3", "--seed", "7", "--quiet"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(V3_PATH), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    child = subprocess.run([sys.executable, "-m", "lga.cli", *argv, "--out", str(tmp_path / "v3.npz")],
                           env=env, capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr
    assert main([*argv, "--out", str(tmp_path / "v4.npz")]) == 0
    old, new = Demonstrations.load(tmp_path / "v3.npz"), Demonstrations.load(tmp_path / "v4.npz")
    assert (old.metadata["mpe2"]["mpe2"], new.metadata["mpe2"]["mpe2"]) == ("1.1.1", "1.2.0")
    assert checksum(old.arrays()) == checksum(new.arrays())


def test_v4_options_are_refused_elsewhere(tmp_path: Path, capsys):
    for env in ("simple_spread_v3", "lga"):
        assert main(["record", "--env", env, "--radius", "0.5", "--out", str(tmp_path / "x.npz")]) == 2
        assert "partial observability is simple_spread_v4's" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("flag, value", [("--radius", "0"), ("--radius", "nan"), ("--agent-neighbors", "0")])
def test_bad_v4_values(tmp_path: Path, capsys, flag: str, value: str):
    assert main(["record", "--env", "simple_spread_v4", flag, value, "--out", str(tmp_path / "x.npz")]) == 2
    assert flag in capsys.readouterr().err
