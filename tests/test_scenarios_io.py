"""Scenarios through every interface: the PettingZoo adapter and its renderer, `lga generate
--scenario`, and evaluate / render of a run in the scenario its data came from, re-tasked by
a schedule."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from lga.cli.main import build_parser, main
from lga.config import SCENARIOS, EnvConfig, scenario_config
from lga.data.dataset import Demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.pettingzoo import NavParallelEnv, landmark_color
from lga.env.rollout import rollout
from lga.evaluation import evaluate
from lga.runs import load_run

TINY = ["--iterations", "2", "--steps-per-iteration", "20", "--batch-size", "128", "--hidden", "16",
        "--quiet"]


def fails(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    return err


def pixel(frame: np.ndarray, xy: list[float], extent: float = 1.5) -> tuple[int, ...]:
    """Colour of the pixel at world point xy in a frame showing [-extent, extent]^2."""
    h, w, _ = frame.shape
    return tuple(int(c) for c in frame[int((extent - xy[1]) / (2 * extent) * h),
                                       int((xy[0] + extent) / (2 * extent) * w)])


# ------------------------------------------------------------------------------ PettingZoo


@pytest.mark.parametrize("name", SCENARIOS)
def test_parallel_api_for_every_scenario(name):
    env = NavParallelEnv(scenario_config(name))
    parallel_api_test(env, num_cycles=1000)
    env.close()


def test_infos_and_frames_follow_moving_landmarks():
    env = NavParallelEnv(EnvConfig(scenario="moving"), render_mode="rgb_array", render_size=300)
    start = [[0.5, 0.5], [-0.5, -0.2], [-0.9, 0.6]]
    vel = [[-0.4, 0.0], [0.0, 0.3], [0.3, -0.2]]
    _, infos = env.reset(seed=0, options={"agent_pos": [[-1.0, -1.0], [0.2, -0.9], [1.0, -0.5]],
                                          "landmark_pos": start, "landmark_vel": vel})
    zero = {a: np.zeros(2, np.float32) for a in env.agents}
    for _ in range(10):  # 1 s: every landmark moved by its velocity (none reaches the edge)
        _, _, _, _, infos = env.step(zero)
    moved = np.asarray(start) + np.asarray(vel)
    np.testing.assert_allclose(infos["agent_0"]["goals"], moved, atol=1e-5)
    own = env.core.state.assignment[0].tolist()
    np.testing.assert_allclose(infos["agent_1"]["goal"], moved[own[1]], atol=1e-5)
    frame = env.render()
    assert frame is not None
    background = pixel(frame, [1.4, 1.4])
    for k in range(3):
        assert pixel(frame, moved[k].tolist()) == landmark_color(k)  # drawn where it is now
        assert pixel(frame, start[k]) == background  # and no longer where it started


def test_a_schedule_retasks_the_adapters_agents():
    env = NavParallelEnv(render_mode="rgb_array", render_size=300)
    lm = [[0.5, 0.5], [-0.5, -0.2], [-1.0, 0.6]]
    agents_at = [[-1.0, -1.0], [0.2, -0.9], [1.0, -0.5]]
    _, infos = env.reset(seed=0, options={"agent_pos": agents_at, "landmark_pos": lm,
                                          "schedule": [(0, [0, 1, 2]), (3, [2, 1, 0])]})
    zero = {a: np.zeros(2, np.float32) for a in env.agents}
    goals = [infos["agent_0"]["goal"].tolist()]
    for _ in range(3):
        _, _, _, _, infos = env.step(zero)
        goals.append(infos["agent_0"]["goal"].tolist())
    np.testing.assert_allclose(goals, [lm[0], lm[0], lm[0], lm[2]], atol=1e-6)  # z^3 = [2, 1, 0]
    frame = env.render()
    assert frame is not None and pixel(frame, agents_at[0]) == landmark_color(2)  # its new colour


# ------------------------------------------------------------------------------------- CLI


def test_generate_takes_a_scenario_and_its_defaults(tmp_path: Path, capsys):
    text = " ".join(build_parser()._subparsers._group_actions[0].choices["generate"]  # type: ignore[union-attr]
                    .format_help().split())
    for flag in ("--scenario {static,swap,moving,relay}", "--swap-rate", "--speed-min", "--speed-max",
                 "--relay-radius", "--relay-separation"):
        assert flag in text, flag
    for argv, want in ((["--scenario", "relay"], (3, 6, 50)),
                       (["--scenario", "relay", "--agents", "2"], (2, 4, 50)),
                       (["--scenario", "relay", "--goals", "9", "--horizon", "20"], (3, 9, 20)),
                       (["--scenario", "swap"], (3, 3, 25))):
        out = tmp_path / "d.npz"
        assert main(["generate", "--episodes", "3", "--out", str(out), "--force", "--quiet", *argv]) == 0
        env = Demonstrations.load(out).metadata["env"]
        assert (env["n_agents"], env["n_goals"], env["horizon"]) == want and env["scenario"] == argv[1]
    fails(capsys, ["generate", "--out", str(tmp_path / "x.npz"), "--scenario", "relay", "--goals", "4"],
          "use --goals 6")
    fails(capsys, ["generate", "--out", str(tmp_path / "x.npz"), "--scenario", "swap", "--swap-rate", "2"],
          "--swap-rate must be >= 0 and <= 1")
    fails(capsys, ["generate", "--out", str(tmp_path / "x.npz"), "--scenario", "spin"], "invalid choice")
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("name", SCENARIOS)
def test_evaluate_and_render_score_a_run_in_its_own_scenario(tmp_path: Path, capsys, name):
    data = tmp_path / "d.npz"
    assert main(["generate", "--episodes", "12", "--scenario", name, "--horizon", "10", "--out", str(data),
                 "--quiet"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "6", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    cfg = scenario_config(name, horizon=10)
    assert result["env"] == cfg.to_dict()
    model = load_run(run).model
    assert result["policy"] == evaluate(model, cfg, episodes=6)["policy"]  # scored on its scenario
    if name != "static":
        assert result["expert"] != evaluate(model, EnvConfig(n_goals=cfg.n_goals, horizon=10),
                                            episodes=6)["expert"]
    k = cfg.n_goals
    schedule = f"0:{k - 1},0,1;4:0,{k - 1},1"
    assert main(["evaluate", str(run), "--episodes", "6", "--schedule", schedule, "--json"]) == 0
    retasked = json.loads(capsys.readouterr().out)
    plan = [(0, [k - 1, 0, 1]), (4, [0, k - 1, 1])]
    assert retasked["policy"] == evaluate(model, cfg, episodes=6, schedule=plan)["policy"]
    expert = rollout(NavEnv(cfg, batch_size=6), PDExpert(), seed=0, options={"schedule": plan})
    expert_reward = float(expert.rewards.sum((1, 2)).double().mean())
    assert retasked["expert"]["team_reward"] == pytest.approx(expert_reward)
    assert retasked["expert"]["team_reward"] != result["expert"]["team_reward"]
    gif = tmp_path / "r.gif"
    assert main(["render", str(run), "--out", str(gif), "--schedule", schedule]) == 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 11


def test_bad_schedules_on_the_command_line_are_one_line_errors(tmp_path: Path, capsys):
    data = tmp_path / "d.npz"
    assert main(["generate", "--episodes", "12", "--horizon", "10", "--out", str(data), "--quiet"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY]) == 0
    capsys.readouterr()
    ev = ["evaluate", str(run), "--episodes", "2", "--schedule"]
    fails(capsys, [*ev, "0:2,0,1;x"], "write STEP:GOAL,GOAL,...")
    fails(capsys, [*ev, "0:2,0"], "give one per agent (3)")
    fails(capsys, [*ev, "3:0,1,2"], "first entry must be at step 0")
    fails(capsys, [*ev, "0:0,1,2;10:1,0,2"], "lie in [0, 10)")
    fails(capsys, [*ev, "0:0,1,2;4:1,1,2"], "distinct goal index in [0, 3)")
    fails(capsys, [*ev, "0:0,1,2", "--assignment", "0,1,2"], "give one")
    fails(capsys, ["render", str(run), "--out", str(tmp_path / "x.gif"), "--schedule", "0:9,0,1"],
          "distinct goal index")
    assert not (tmp_path / "x.gif").exists()
