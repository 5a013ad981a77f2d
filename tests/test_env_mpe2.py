"""Our batched physics against Farama mpe2's simple_spread, step by step, in float64, for both
versions lga records: v4 (mpe2 1.2.0, the venv's) in this process and v3 (mpe2 1.1.1, which
`make venv` installs into .venv/mpe2-1.1.1) in a child process.

For N = 2, 3 and 5 agents and both backends (the compiled numba step and the torch reference,
lga.env.physics): positions and velocities to 1e-9, contact indicators exactly. v3 and v4 at
v4's defaults agree bit for bit, on scripted scenes and on the envs' own seeded scenes with
discrete actions (observations, rewards, terminations, truncations): what lets `lga record --env
simple_spread_v3` build v3 from v4 on mpe2 1.2.0 (lga.data.spread).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mpe2
import mpe2_reference
import numpy as np
import pytest
import torch

from lga.config import EnvConfig
from lga.env.navenv import NavEnv
from lga.env.physics import to_mpe2_action

HORIZON = 25
EPISODES = {2: 80, 3: 100, 5: 40}  # per N; crowded halves make every N collide often
SEEDED = 4  # seeded discrete episodes per N
V3_SCENES = 16  # of the scripted scenes per N (crowded ones: the first half) also run under v3
V3_PATH = Path(sys.prefix) / mpe2_reference.MPE2_V3


def scenes(rng: np.random.Generator, n: int, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Half uniform starts, half crowded starts (agents within about 0.25 of each other)."""
    pos = rng.uniform(-1, 1, size=(episodes, n, 2))
    crowded = episodes // 2
    pos[:crowded] = rng.uniform(-0.12, 0.12, size=(crowded, n, 2)) + rng.uniform(-0.5, 0.5, (crowded, 1, 2))
    landmarks = rng.uniform(-1, 1, size=(episodes, n, 2))
    return pos, landmarks


@pytest.fixture(scope="module")
def inputs() -> dict[str, np.ndarray]:
    """Scenes and actions per N: ours (force commands) and mpe2's (their continuous form)."""
    out: dict[str, np.ndarray] = {}
    for n in sorted(EPISODES):
        rng = np.random.default_rng(1234 + n)
        pos0, landmarks = scenes(rng, n, EPISODES[n])
        ours = rng.uniform(-1.3, 1.3, size=(EPISODES[n], HORIZON, n, 2))  # beyond [-1, 1]: clipping
        out |= {f"{n}/pos0": pos0, f"{n}/landmarks": landmarks, f"{n}/ours": ours,
                f"{n}/actions": to_mpe2_action(ours),
                f"{n}/discrete": rng.integers(0, 5, (SEEDED, HORIZON, n))}
    return out


@pytest.fixture(scope="module")
def v4(inputs) -> dict[str, np.ndarray]:
    assert mpe2.__version__ == "1.2.0"
    return mpe2_reference.run_all({k: v for k, v in inputs.items() if not k.endswith("/ours")})


@pytest.fixture(scope="module")
def v3(inputs, tmp_path_factory) -> dict[str, np.ndarray]:
    """The same rollouts under mpe2 1.1.1's simple_spread_v3, in a child process."""
    assert V3_PATH.is_dir(), f"{V3_PATH}: mpe2 1.1.1 is missing; `make venv` installs it there"
    folder = tmp_path_factory.mktemp("v3")
    np.savez(folder / "in.npz", **{k: v if k.endswith("/discrete") else v[:V3_SCENES]
                                   for k, v in inputs.items() if not k.endswith("/ours")})
    env = {**os.environ, "PYTHONPATH": str(V3_PATH)}
    subprocess.run([sys.executable, str(Path(mpe2_reference.__file__)), str(folder / "in.npz"),
                    str(folder / "out.npz")], check=True, env=env, timeout=300)
    out = dict(np.load(folder / "out.npz"))
    assert str(out.pop("version")) == "1.1.1"
    return out


def ours(inputs, n: int, backend: str):
    pos0, landmarks, actions = inputs[f"{n}/pos0"], inputs[f"{n}/landmarks"], inputs[f"{n}/ours"]
    env = NavEnv(EnvConfig(n_agents=n, n_goals=n), batch_size=len(pos0), dtype=torch.float64,
                 backend=backend)
    env.reset(seed=0, options={"agent_pos": pos0, "landmark_pos": landmarks})
    pos, vel, hits = [], [], []
    for t in range(HORIZON):
        out = env.step(torch.from_numpy(actions[:, t]))
        pos.append(env.state.pos.numpy().copy())
        vel.append(env.state.vel.numpy().copy())
        hits.append(out.collisions.numpy().copy())
    return np.stack(pos, 1), np.stack(vel, 1), np.stack(hits, 1)


@pytest.mark.parametrize("n", sorted(EPISODES))
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_positions_velocities_and_contacts_match_mpe2_v4(inputs, v4, n, backend):
    our_pos, our_vel, our_hits = ours(inputs, n, backend)
    np.testing.assert_allclose(our_pos, v4[f"{n}/pos"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(our_vel, v4[f"{n}/vel"], rtol=0, atol=1e-9)
    assert v4[f"{n}/hits"].sum() > 100, "the crowded starts must produce collisions for the test to bite"
    np.testing.assert_array_equal(our_hits, v4[f"{n}/hits"])


def test_v3_of_mpe2_1_1_1_is_v4_of_mpe2_1_2_0_bit_for_bit(v3, v4):
    assert v3.keys() == v4.keys() and len(v3) == len(EPISODES) * (3 + 6 * SEEDED)
    for key in sorted(v4):
        want = v4[key] if "/seeded" in key else v4[key][:V3_SCENES]
        np.testing.assert_array_equal(v3[key], want, err_msg=key)
    assert sum(v3[f"{n}/hits"].sum() for n in EPISODES) > 100  # the compared scenes collide
    assert all(v4[f"{n}/seeded0/trunc"][-1].all() and not v4[f"{n}/seeded0/term"].any() for n in EPISODES)


def test_mpe2_action_mapping_is_exact():
    u = np.array([[0.3, -0.7], [-1.0, 1.0], [0.0, 0.0]])
    a = to_mpe2_action(u)
    np.testing.assert_array_equal(a[:, 2] - a[:, 1], u[:, 0])
    np.testing.assert_array_equal(a[:, 4] - a[:, 3], u[:, 1])
    assert (a >= 0).all() and (a <= 1).all() and (a[:, 0] == 0).all()
