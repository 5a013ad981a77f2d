"""A trained run in any PettingZoo ParallelEnv loop (issue 17, item 14): `lga.Policy` on lga's
nav_v0 and on mpe2's spread (v3 and v4), and the exported program, which a process that never
imports lga runs to the same actions.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import lga
from lga import nav_v0
from lga.cli.main import main
from lga.data.generate import generate_demonstrations
from lga.data.record import record
from lga.data.spread import SpreadController, agent_positions, assigned_landmarks, landmarks, make_env
from lga.errors import InputError
from lga.models import Inputs

TINY = ["--iterations", "2", "--max-iterations", "none", "--steps-per-iteration", "20", "--hidden", "16",
        "--batch-size", "64", "--quiet"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A run on lga's env (continuous actions) and one on mpe2's spread v4 (discrete actions)."""
    root = tmp_path_factory.mktemp("policy")
    nav = generate_demonstrations(6, seed=0).save(root / "nav.npz")
    env = make_env(3, 25, "v4")
    controller = SpreadController(env, noise=0.1)
    spread = record(env, controller, landmarks, 6, seed=0, positions_fn=agent_positions,
                    assignments_fn=controller.assignments).save(root / "spread.npz")
    for name, data in (("nav", nav), ("spread", spread)):
        assert main(["train", "--method", "lga", "--data", str(data), "--out", str(root / name), *TINY]) == 0
    return {"nav": root / "nav", "spread": root / "spread", "root": root}


def test_the_policy_drives_nav_v0_as_the_decoder_acts(runs):
    policy = lga.Policy.load(runs["nav"])
    model = lga.load(runs["nav"]).model
    env = nav_v0.parallel_env()
    observations, infos = env.reset(seed=3)
    steps = 0
    while env.agents:
        actions = policy(observations, infos)
        obs = torch.as_tensor(np.stack([observations[a] for a in env.agents]))[None]
        goal = torch.as_tensor(np.stack([infos[a]["goal"] for a in env.agents]))[None]
        want = model.act(obs, goal)[0].numpy()
        assert list(actions) == env.agents
        np.testing.assert_array_equal(np.stack(list(actions.values())), want)
        observations, _, _, _, infos = env.step(actions)
        steps += 1
    assert steps == 25


def test_the_goal_is_whatever_the_operator_gives(runs):
    """Re-tasking: a goal reader of its own moves the actions; no reader and no infos goal is refused."""
    env = nav_v0.parallel_env()
    observations, infos = env.reset(seed=0)
    own = lga.Policy.load(runs["nav"])(observations, infos)
    swapped = {a: infos[b]["goal"] for a, b in zip(env.agents, env.agents[1:] + env.agents[:1], strict=True)}
    other = lga.Policy.load(runs["nav"], goal=lambda agent, obs, info: swapped[agent])(observations, infos)
    assert all(not np.allclose(own[a], other[a]) for a in env.agents)
    with pytest.raises(InputError, match="has no 'goal'"):
        lga.Policy.load(runs["nav"])(observations, {})


@pytest.mark.parametrize("version", ["v3", "v4"])
def test_the_policy_acts_in_mpe2_spread(runs, version: str):
    """mpe2's spread has no goals in its infos: the operator's assignment z names each agent's
    landmark; the actions are the decoder's most likely discrete ones for it."""
    env = make_env(3, 25, version)
    observations, infos = env.reset(seed=5)
    z = [2, 0, 1]
    policy = lga.Policy.load(runs["spread"], goal=assigned_landmarks(env, z))
    model = lga.load(runs["spread"]).model
    steps = 0
    while env.agents:
        actions = policy(observations, infos)
        obs = torch.as_tensor(np.stack([observations[a] for a in env.agents]))
        world = env.unwrapped.world
        goal = torch.as_tensor(np.stack([world.landmarks[k].state.p_pos for k in z]), dtype=torch.float32)
        pos = torch.as_tensor(np.stack([ag.state.p_pos for ag in world.agents]), dtype=torch.float32)
        want = model.mean_action(Inputs(obs, None, goal - obs[:, 2:4])).numpy()
        np.testing.assert_allclose(pos, obs[:, 2:4], atol=1e-6)  # the default position reader
        assert [actions[a] for a in env.agents] == want.tolist()
        assert all(isinstance(u, int) and 0 <= u < 5 for u in actions.values())
        observations, _, _, _, infos = env.step(actions)
        steps += 1
    assert steps == 25


CLEAN = """
import json, sys
import numpy as np, torch
inputs = dict(np.load(sys.argv[1]))
out = {}
for name in ("nav", "spread"):
    program = torch.export.load(sys.argv[2] + f"/{name}.pt2").module()
    out[name] = program(*(torch.from_numpy(inputs[f"{name}/{k}"]) for k in ("obs", "goal", "position")))
np.savez(sys.argv[3], **{k: v.detach().numpy() for k, v in out.items()})
print(json.dumps(sorted(m for m in sys.modules if m == "lga" or m.startswith("lga."))))
"""


def test_the_exported_policy_gives_the_same_actions_without_lga(runs, tmp_path: Path, capsys):
    rng = np.random.default_rng(0)
    inputs, want = {}, {}
    for name, obs_dim in (("nav", 8), ("spread", 18)):
        out = tmp_path / f"{name}.pt2"
        assert main(["export", str(runs[name]), "--to", "policy", "--out", str(out)]) == 0
        obs = rng.normal(size=(7, 3, obs_dim)).astype(np.float32)
        goal = rng.uniform(-1, 1, size=(7, 3, 2)).astype(np.float32)
        inputs |= {f"{name}/obs": obs, f"{name}/goal": goal, f"{name}/position": obs[..., 2:4].copy()}
        want[name] = lga.Policy.load(runs[name]).actions(obs, goal, obs[..., 2:4])
    assert "torch alone" in capsys.readouterr().out
    np.savez(tmp_path / "in.npz", **inputs)
    child = subprocess.run([sys.executable, "-c", CLEAN, str(tmp_path / "in.npz"), str(tmp_path),
                            str(tmp_path / "out.npz")], capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr
    assert json.loads(child.stdout.strip().splitlines()[-1]) == []  # lga was never imported there
    got = np.load(tmp_path / "out.npz")
    np.testing.assert_allclose(got["nav"], want["nav"], rtol=0, atol=1e-6)
    assert got["spread"].dtype == np.int64 and (got["spread"] == want["spread"]).all()
    extra = {"lga.json": ""}
    torch.export.load(tmp_path / "spread.pt2", extra_files=extra)
    assert json.loads(extra["lga.json"])["actions"] == "int64 indices [B, N]"


def test_the_documented_example_runs(tmp_path: Path, monkeypatch):
    """docs/policy.md's blocks, in order, as they stand: nav_v0, mpe2's spread v3 and v4, the export."""
    monkeypatch.chdir(tmp_path)
    text = (Path(__file__).resolve().parents[1] / "docs" / "policy.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/policy.md block {i + 1}", "exec"), namespace)
    assert len(blocks) == 4 and namespace["actions"].shape == (1, 3, 2)
    assert not namespace["env"].agents and (tmp_path / "nav.pt2").is_file()  # every loop ran to its end
