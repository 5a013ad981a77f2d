"""The CLI verbs end to end on tiny configurations: options derived from the configs, runs that
carry their environment, and the reproduce / plot / render / demo paths."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import lga.experiments.grid
import lga.experiments.runner
from lga.cli.main import build_parser, main
from lga.config import EnvConfig
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.runs import load_run

TINY = ["--iterations", "2", "--max-iterations", "none", "--steps-per-iteration", "20", "--batch-size",
        "128", "--hidden", "16", "--quiet"]


def fails(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    return err


def test_every_config_field_is_an_option_with_help_and_default():
    parser = build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]  # type: ignore[union-attr]
    text = train.format_help()
    for flag in ("--lr", "--batch-size", "--steps-per-iteration", "--hidden", "--layers", "--threads",
                 "--posterior", "--no-one-goal-per-agent", "--tol", "--min-std"):
        assert flag in text, flag
    lr = next(a for a in train._actions if "--lr" in a.option_strings)
    assert "0.001" in (lr.help or "") and "0.0005" in (lr.help or "")  # the default's and the paper's
    args = parser.parse_args(["train", "--method", "lga", "--data", "d", "--out", "o", "--lr", "0.01",
                              "--hidden", "8", "--posterior", "step", "--no-one-goal-per-agent"])
    from lga.cli.run_verbs import train_config

    cfg = train_config(args)
    assert (cfg.lr, cfg.model.hidden, cfg.one_goal_per_agent, cfg.iterations) == (0.01, 8, False, 10)
    assert (cfg.step_epochs, cfg.max_iterations) == (7.0, 30)  # the default preset's EM settings
    paper = train_config(parser.parse_args(["train", "--method", "lga", "--preset", "paper", "--data", "d",
                                            "--out", "o", "--iterations", "3"]))
    assert (paper.iterations, paper.tol, paper.posterior) == (3, 1e-4, "step")


def test_bad_option_values_are_one_line_errors(tmp_path: Path, capsys):
    out = str(tmp_path / "d.npz")
    fails(capsys, ["generate", "--out", out, "--noise", "nan"], "finite")
    fails(capsys, ["generate", "--out", out, "--seed", "-1"], "--seed must be at least 0")
    fails(capsys, ["generate", "--out", out, "--agents", "4", "--goals", "3"], "n_goals=3 < n_agents=4")
    fails(capsys, ["train", "--method", "lga", "--data", out, "--out", "r", "--posterior", "x"],
          "invalid choice")
    fails(capsys, ["train", "--method", "lga", "--data", out, "--out", "r", "--lr", "-1"], "--lr must be > 0")
    fails(capsys, ["reproduce", "--out", "r", "--methods", "bc,gail"], "unknown gail")
    assert not (tmp_path / "d.npz").exists() and not Path("r").exists()


@pytest.mark.parametrize("n", [4, 5])
def test_evaluate_and_render_rebuild_the_runs_environment(tmp_path: Path, capsys, n):
    data = tmp_path / "d.npz"
    assert main(["generate", "--episodes", "12", "--agents", str(n), "--goals", str(n), "--horizon", "10",
                 "--out", str(data), "--quiet"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), *TINY]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["env"]["n_agents"], result["env"]["horizon"]) == (n, 10)
    gif = tmp_path / "r.gif"
    reverse = ",".join(str(i) for i in reversed(range(n)))
    assert main(["render", str(run), "--out", str(gif), "--assignment", reverse]) == 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 11  # the run's own horizon, start included
    fails(capsys, ["render", str(run), "--out", str(gif)], "pass --force")
    fails(capsys, ["evaluate", str(run), "--assignment", "0,1"], f"one goal index per agent ({n})")


def test_a_run_on_data_from_elsewhere_needs_a_named_env(tmp_path: Path, capsys):
    gen = generate_demonstrations(12, seed=2)
    mine = Demonstrations.from_arrays(gen.observations, gen.actions, gen.goals,  # no env metadata
                                      positions=gen.positions)
    data = mine.save(tmp_path / "mine.npz")
    run = tmp_path / "run"
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY]) == 0
    capsys.readouterr()
    fails(capsys, ["evaluate", str(run)], "--builtin-env")
    fails(capsys, ["render", str(run), "--out", str(tmp_path / "x.gif")], "--builtin-env")
    assert not (tmp_path / "x.gif").exists()
    assert main(["evaluate", str(run), "--builtin-env", "--episodes", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["env"]["horizon"] == EnvConfig().horizon


def test_reproduce_plot_render_on_a_grid_cell(tmp_path: Path, capsys):
    results = tmp_path / "R"
    assert main(["reproduce", "--out", str(results), "--methods", "bc,lga", "--demos", "20", "--seeds", "0",
                 "--eval-episodes", "5", *TINY]) == 0
    out = capsys.readouterr().out
    assert "| 20 | lga | default | 1 |" in out and "fig2.png" in out
    records = json.loads((results / "results.json").read_text())
    assert {r["method"] for r in records} == {"bc", "lga"}
    run = results / "runs" / next(r["cell"] for r in records if r["method"] == "lga")
    assert load_run(run).config.model.hidden == 16  # a grid cell is a run folder every verb opens
    assert main(["evaluate", str(run), "--episodes", "5"]) == 0
    assert main(["render", str(run), "--out", str(tmp_path / "cell.gif")]) == 0
    assert main(["infer", str(run), "--data", str(results / "data" / "seed0.npz"),
                 "--out", str(tmp_path / "lam.npz")]) == 0
    with np.load(tmp_path / "lam.npz") as f:
        assert f["posterior"].shape[1:] == (25, 3, 3)
    figures = tmp_path / "figs"
    assert main(["plot", str(results), "--out", str(figures)]) == 0
    assert {p.name for p in figures.iterdir()} >= {"fig2.png", "fig3.png", "fig_assignment.png"}


def test_demo_runs_the_quick_grid(tmp_path: Path, monkeypatch, capsys):
    seen = {}

    def fake_reproduce(out, grid, **kwargs):
        seen.update(out=out, grid=grid, **kwargs)
        return []

    monkeypatch.setattr(lga.experiments.runner, "reproduce", fake_reproduce)
    monkeypatch.setattr("lga.plots.figures.plot_all", lambda out: [])
    assert main(["demo", "--out", str(tmp_path / "demo"), "--workers", "1"]) == 0
    assert seen["grid"] == lga.experiments.grid.QUICK and seen["out"] == str(tmp_path / "demo")
    assert seen["workers"] == 1


def test_infer_reports_each_methods_own_assignment(tmp_path: Path, capsys):
    data = generate_demonstrations(40, seed=9).save(tmp_path / "d.npz")
    reports = {}
    for method in ("hard-em", "bc", "oracle", "lga"):
        run = tmp_path / method
        assert main(["train", "--method", method, "--data", str(data), "--out", str(run), *TINY,
                     "--iterations", "3", "--steps-per-iteration", "60", "--hidden", "32"]) == 0
        capsys.readouterr()
        assert main(["infer", str(run), "--data", str(data), "--out", str(tmp_path / f"{method}.npz"),
                     "--json"]) == 0
        reports[method] = json.loads(capsys.readouterr().out)
        with np.load(tmp_path / f"{method}.npz") as f:
            lam = f["posterior"]
        if method != "lga":  # hard assignments: one goal per (step, agent), one agent per goal
            assert set(np.unique(lam)) == {0.0, 1.0} and (lam.sum(-2) <= 1).all()
        if method == "bc":  # bc's permutation is fixed over each episode
            assert (lam == lam[:, :1]).all()
    assert reports["oracle"]["acc_step"] == 1.0
    assert reports["bc"]["acc_step"] < 0.6 < reports["hard-em"]["acc_step"]
    assert reports["lga"]["posterior"] == "chain"
    assert main(["infer", str(tmp_path / "lga"), "--data", str(data), "--out", str(tmp_path / "s.npz"),
                 "--posterior", "step", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["posterior"] == "step"
    fails(capsys, ["infer", str(tmp_path / "bc"), "--data", str(data), "--out", str(tmp_path / "x.npz"),
                   "--posterior", "step"], "only lga has a posterior")
    unlabeled = Demonstrations.from_arrays(*(np.load(data)[k] for k in ("observations", "actions", "goals")),
                                           positions=np.load(data)["positions"])
    plain = unlabeled.save(tmp_path / "plain.npz")
    fails(capsys, ["infer", str(tmp_path / "oracle"), "--data", str(plain), "--out", str(tmp_path / "o.npz")],
          "hidden labels")


def test_a_run_of_another_lga_version_is_refused_naming_its_fields(tmp_path: Path, capsys):
    data, run = tmp_path / "d.npz", tmp_path / "run"
    assert main(["generate", "--episodes", "8", "--horizon", "10", "--out", str(data), "--quiet"]) == 0
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), *TINY]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "4", "--json"]) == 0
    config = json.loads((run / "config.json").read_text())
    good = json.dumps(config)
    del config["train"]["settle_tol"]  # as an older lga wrote it
    (run / "config.json").write_text(json.dumps(config))
    fails(capsys, ["evaluate", str(run)], "another lga version (missing settle_tol)")
    config = json.loads(good)
    config["train"]["no_such_field"] = 1
    (run / "config.json").write_text(json.dumps(config))
    fails(capsys, ["evaluate", str(run)], "unknown no_such_field")


@pytest.mark.parametrize("env", [EnvConfig(), EnvConfig(n_agents=4, n_goals=6, horizon=7),
                                 EnvConfig(scenario="relay", n_agents=2, n_goals=4, horizon=9)],
                         ids=["paper", "k-above-n", "relay"])
def test_the_size_check_counts_every_array_a_generated_dataset_holds(env: EnvConfig):
    from lga.cli.common import dataset_bytes

    demos = generate_demonstrations(3, seed=0, env_config=env)
    assert dataset_bytes(3, env) == sum(a.nbytes for a in demos.arrays().values())
