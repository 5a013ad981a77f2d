"""Training: LGA recovers planted assignments and beats BC; no label leaks; determinism; resume."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from lga.cli.main import main
from lga.config import EnvConfig, ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.errors import InputError
from lga.evaluation import assignment_accuracy, evaluate, score_policy
from lga.methods import inferred_assignment
from lga.runs import load_run
from lga.trainer import restart_seed, train

M = 80
TINY = dict(iterations=6, steps_per_iteration=80, batch_size=256, lr=2e-3, model=ModelConfig(hidden=64),
            max_iterations=None)


@pytest.fixture(scope="module")
def demos() -> Demonstrations:
    return generate_demonstrations(M, seed=11)


def tiny(method: str, **kw):
    return preset_config(method, **{**TINY, **kw})


def weights_bytes(model: torch.nn.Module) -> bytes:
    return b"".join(p.detach().numpy().tobytes() for p in model.state_dict().values())


@pytest.fixture(scope="module")
def trained(demos):
    z = demos.hidden_assignments
    runs = {}
    for method in ("lga", "bc"):
        def monitor(it, w):
            return assignment_accuracy(w.view(M, 25, 3, 3).numpy(), z)
        runs[method] = train(demos, tiny(method), monitor=monitor)
    return runs


def test_lga_recovers_the_planted_assignment(trained, demos):
    acc = trained["lga"].metrics[-1]
    assert acc["acc_step"] > 0.9 and acc["acc_episode"] > 0.9
    lam = inferred_assignment(trained["lga"].model, tiny("lga"), demos)
    assert lam.shape == (M, 25, 3, 3)
    assert assignment_accuracy(lam, demos.hidden_assignments)["acc_step"] > 0.9


def test_lga_beats_bc(trained):
    scores = {m: evaluate(r.model, EnvConfig(), episodes=200, seed=3) for m, r in trained.items()}
    assert scores["lga"]["normalised_reward"] > scores["bc"]["normalised_reward"] + 0.2
    assert scores["lga"]["policy"]["success"] > scores["bc"]["policy"]["success"] + 0.3


def test_retasking_follows_the_given_assignment(trained):
    model = trained["lga"].model
    for z in ([0, 1, 2], [2, 0, 1]):
        assert score_policy(model.act, EnvConfig(), 100, seed=5, assignment=z).success > 0.8


def test_learners_never_read_the_hidden_assignment(demos):
    shuffled = dataclasses.replace(demos, hidden_assignments=np.roll(demos.hidden_assignments, 1, axis=-1))
    for method in ("lga", "bc", "hard-em"):
        a = train(demos, tiny(method, iterations=2))
        b = train(shuffled, tiny(method, iterations=2))
        assert weights_bytes(a.model) == weights_bytes(b.model), method
    a = train(demos, tiny("oracle", iterations=2))
    b = train(shuffled, tiny("oracle", iterations=2))
    assert weights_bytes(a.model) != weights_bytes(b.model)  # the oracle does read them


def test_same_seed_same_weights_other_seed_differs(demos):
    a = train(demos, tiny("lga", iterations=2, seed=4))
    b = train(demos, tiny("lga", iterations=2, seed=4))
    c = train(demos, tiny("lga", iterations=2, seed=5))
    assert weights_bytes(a.model) == weights_bytes(b.model) != weights_bytes(c.model)


def test_restarts_go_on_from_the_start_of_highest_log_evidence(demos):
    cfg = tiny("lga", iterations=4, restarts=3, restart_iterations=2)
    result = train(demos, cfg)
    # each restart is the plain run from its own seed, scored by its next E-step's evidence
    alone = [train(demos, dataclasses.replace(cfg, restarts=1, seed=restart_seed(cfg.seed, r),
                                              iterations=3, max_iterations=None), stop_after=3)
             for r in range(3)]
    assert result.restart_evidence == [a.metrics[2]["log_evidence"] for a in alone]
    assert len(set(result.restart_evidence)) == 3 and restart_seed(cfg.seed, 0) == cfg.seed
    best = int(np.argmax(result.restart_evidence))
    assert result.restart == best and [r["restart"] for r in result.metrics] == [best] * (4 + 1)  # final fit
    plain = train(demos, dataclasses.replace(cfg, restarts=1, seed=restart_seed(cfg.seed, best)))
    assert weights_bytes(plain.model) == weights_bytes(result.model)
    assert [r["objective"] for r in plain.metrics] == [r["objective"] for r in result.metrics]
    bc = train(demos, tiny("bc", iterations=2, restarts=3))  # no evidence to choose by
    assert bc.restart == 0 and len(bc.restart_evidence) == 1


@pytest.mark.parametrize("method, extra", [("lga", dict(posterior="episode")), ("bc", {}),
                                           ("lga", dict(posterior="chain")), ("hard-em-viterbi", {}),
                                           ("lga", dict(restarts=2, restart_iterations=1)),
                                           ("lga", dict(commitment=True))])
def test_resume_reaches_the_uninterrupted_result(demos, tmp_path: Path, method, extra):
    cfg = tiny(method, iterations=4, **extra)
    full = train(demos, cfg, run_dir=tmp_path / "full")
    train(demos, cfg, run_dir=tmp_path / "cut", stop_after=2)
    assert not (tmp_path / "cut" / "model.pt").exists()
    resumed = train(demos, cfg, run_dir=tmp_path / "cut", resume=True)
    assert weights_bytes(full.model) == weights_bytes(resumed.model)
    assert [r["objective"] for r in full.metrics] == [r["objective"] for r in resumed.metrics]
    # the header, the 4 EM steps, and the final fit where lga's commitment chain runs (the chain
    # posterior on vector data with positions)
    rows = 1 + 4 + (method == "lga" and cfg.posterior == "chain")
    assert len((tmp_path / "cut" / "metrics.csv").read_text().splitlines()) == rows
    with pytest.raises(InputError, match="--data differs"):
        train(demos.subset(M - 1), cfg, run_dir=tmp_path / "cut", resume=True)


def test_cli_train_evaluate_infer_and_errors(demos, tmp_path: Path, capsys):
    data = demos.save(tmp_path / "d.npz")
    run = tmp_path / "run"
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run),
                 "--iterations", "2", "--quiet"]) == 0
    assert {"config.json", "metrics.csv", "checkpoint.pt", "model.pt"} <= {p.name for p in run.iterdir()}
    model_bytes = (run / "model.pt").read_bytes()
    capsys.readouterr()

    def fails(argv, needle):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err

    fails(["train", "--method", "gail", "--data", str(data), "--out", str(run)], "invalid choice")
    fails(["train", "--method", "bc", "--data", str(data), "--out", str(run)], "a finished run is there")
    if not torch.cuda.is_available():
        fails(["train", "--method", "bc", "--data", str(data), "--out", str(tmp_path / "r2"),
               "--device", "cuda"], "CUDA is not available")
    other = generate_demonstrations(5, seed=0, env_config=EnvConfig(n_agents=2, n_goals=3))
    other_path = other.save(tmp_path / "n2.npz")
    fails(["infer", str(run), "--data", str(other_path), "--out", str(tmp_path / "l.npz")], "n_agents=2")
    fails(["train", "--method", "bc", "--data", str(other_path), "--out", str(run), "--resume"], "n_agents=2")
    fails(["evaluate", str(tmp_path / "nothing")], "no config.json")
    assert (run / "model.pt").read_bytes() == model_bytes

    assert main(["evaluate", str(run), "--episodes", "10", "--json"]) == 0
    assert '"normalised_reward"' in capsys.readouterr().out
    fails(["evaluate", str(run), "--assignment", "0,3,1"], "goal indices in [0, 3)")
    assert main(["infer", str(run), "--data", str(data), "--out", str(tmp_path / "lam.npz"), "--json"]) == 0
    assert '"acc_step"' in capsys.readouterr().out
    with np.load(tmp_path / "lam.npz", allow_pickle=False) as f:
        assert f["posterior"].shape == (M, 25, 3, 3)

    (run / "model.pt").write_bytes(model_bytes[: len(model_bytes) // 3])
    fails(["evaluate", str(run)], "corrupt checkpoint")


def test_hard_em_recovers_the_assignment_and_beats_bc(demos, trained):
    z = demos.hidden_assignments

    def monitor(it, w):
        return assignment_accuracy(w.view(M, 25, 3, 3).numpy(), z)

    hard = train(demos, tiny("hard-em"), monitor=monitor)
    assert hard.metrics[-1]["acc_step"] > 0.85
    scores = {m: evaluate(r.model, EnvConfig(), episodes=200, seed=3)["normalised_reward"]
              for m, r in (("hard-em", hard), ("bc", trained["bc"]))}
    assert scores["hard-em"] > scores["bc"] + 0.2


def test_per_step_posterior_and_the_papers_tol_m_step_train(demos):
    z = demos.hidden_assignments

    def monitor(it, w):
        return assignment_accuracy(w.view(M, 25, 3, 3).numpy(), z)

    step = train(demos, preset_config("lga", "step", **TINY), monitor=monitor)
    assert step.metrics[-1]["acc_step"] > 0.5  # above chance (1/3); the paper's posterior is weak
    paper = train(demos, preset_config("lga", "paper", iterations=3, max_epochs_per_iteration=3,
                                       batch_size=512, model=ModelConfig(hidden=32)), monitor=monitor)
    updates = [r["m_steps"] for r in paper.metrics]
    per_epoch = -(-M * 25 * 3 * 3 // 512)  # the first M-step fits every (step, agent, goal) row
    assert updates[0] % per_epoch == 0 and all(0 < u <= 3 * per_epoch for u in updates)
    objectives = [r["objective"] for r in paper.metrics]
    assert all(np.isfinite(objectives)) and objectives[-1] < objectives[0]


def test_accuracy_near_switches_counts_the_steps_around_each_change():
    z = np.zeros((1, 10, 2), dtype=np.int64)
    z[0, 5:, 0] = 1  # agent 0 changes goal between steps 4 and 5; agent 1 never does
    lam = np.eye(3)[z]  # a perfect posterior ...
    lam[0, 3, 0] = np.eye(3)[2]  # ... except one step just before the change
    acc = assignment_accuracy(lam, z)
    assert acc["acc_near_switch"] == 0.75  # steps 3, 4, 5, 6 of agent 0; one wrong
    assert acc["acc_step"] == 19 / 20
    assert "acc_near_switch" not in assignment_accuracy(lam, np.zeros_like(z))


def test_accuracy_leaves_out_the_padding_of_shorter_episodes():
    # Episode 1 is 4 steps long; its padding holds zero-filled labels and a posterior on goal 2.
    z = np.ones((2, 8, 2), dtype=np.int64)
    z[1, 4:] = 0
    lam = np.eye(3)[np.ones_like(z)]
    lam[1, 4:] = np.eye(3)[2]
    mask = np.arange(8)[None, :] < np.array([8, 4])[:, None]
    acc = assignment_accuracy(lam, z, mask)
    assert acc == {"acc_step": 1.0, "acc_episode": 1.0, "ece": 0.0}  # no switch into the padding either
    lam[1, 3, 0] = np.eye(3)[0]
    assert assignment_accuracy(lam, z, mask)["acc_step"] == 23 / 24
    assert assignment_accuracy(lam, z)["acc_step"] < 0.75  # counted with the padding


@pytest.fixture(scope="module")
def swap_demos() -> Demonstrations:
    return generate_demonstrations(M, seed=12, env_config=EnvConfig(scenario="swap", swap_rate=0.08))


def test_the_chain_follows_switching_goals_the_episode_tied_posterior_cannot(swap_demos):
    z = swap_demos.hidden_assignments
    assert (z[:, 1:] != z[:, :-1]).any(-1).mean() > 0.05  # the data really switches

    def monitor(it, w):
        return assignment_accuracy(w.view(M, 25, 3, 3).numpy(), z)

    chain = train(swap_demos, tiny("lga", posterior="chain"), monitor=monitor).metrics[-1]
    tied = train(swap_demos, tiny("lga", posterior="episode"), monitor=monitor).metrics[-1]
    assert chain["acc_step"] > tied["acc_step"] + 0.1
    assert chain["acc_near_switch"] > tied["acc_near_switch"] + 0.2
    planted = (z[:, 1:] != z[:, :-1]).any(-1).mean()  # switches of the joint map per transition
    assert 0.3 * planted < chain["switch_rate"] < 3 * planted


def test_on_static_data_the_learned_switch_rate_falls_and_the_chain_is_the_tied_posterior(demos):
    cfg = tiny("lga", posterior="chain", iterations=8)
    result = train(demos, cfg)
    rates = [r["switch_rate"] for r in result.metrics[1:]]
    assert rates[0] == cfg.switch_rate and rates[-1] < rates[0] / 4
    state = {"eps": result.metrics[-1]["switch_rate"], "beta": result.metrics[-1]["exclusivity"]}
    lam_chain = inferred_assignment(result.model, cfg, demos, state)
    tied = tiny("lga", posterior="episode", one_goal_per_agent=True)
    lam_tied = inferred_assignment(result.model, tied, demos)
    assert (lam_chain.argmax(-1) == lam_tied.argmax(-1)).mean() > 0.99


def test_hard_em_viterbi_learns_the_switch_rate_and_follows_switches(swap_demos):
    z = swap_demos.hidden_assignments

    def monitor(it, w):
        return assignment_accuracy(w.view(M, 25, 3, 3).numpy(), z)

    viterbi = train(swap_demos, tiny("hard-em-viterbi"), monitor=monitor).metrics
    assert viterbi[-1]["acc_step"] > 0.85 and viterbi[-1]["switch_rate"] != viterbi[1]["switch_rate"]


def test_em_goes_on_until_the_assignment_settles(swap_demos, tmp_path: Path):
    cfg = tiny("lga", posterior="chain", iterations=2, max_iterations=12, settle_tol=0.01)
    result = train(swap_demos, cfg)
    changed = [r["changed"] for r in result.metrics if not r.get("final_fit")]
    assert 2 < len(changed) <= 12 and result.metrics[-1]["final_fit"] == 1
    assert all(c > 0.01 for c in changed[2:-1])  # it went on while the assignment moved ...
    assert len(changed) == 12 or changed[-1] <= 0.01  # ... and stopped once it had settled
    bc = train(swap_demos, tiny("bc", iterations=3, max_iterations=12))
    assert len(bc.metrics) == 3  # a fixed assignment is settled at once
    # resuming mid-way reaches the same number of iterations and the same weights
    train(swap_demos, cfg, run_dir=tmp_path / "cut", stop_after=3)
    resumed = train(swap_demos, cfg, run_dir=tmp_path / "cut", resume=True)
    assert len(resumed.metrics) == len(result.metrics)
    assert weights_bytes(resumed.model) == weights_bytes(result.model)
    assert (tmp_path / "cut" / "model.pt").exists()


def test_final_fit_makes_the_oracles_budget_of_updates_after_em_and_resumes_exactly(demos, tmp_path: Path):
    # 7 passes over 20 demonstrations' 1 500 rows take 42 updates of 256: the cap binds in EM,
    # not in the final fit
    few = demos.subset(20)
    cfg = tiny("lga", iterations=3, step_epochs=7.0)
    assert cfg.final_fit  # the default preset's
    full = train(few, cfg, run_dir=tmp_path / "full")
    capped = train(few, dataclasses.replace(cfg, final_fit=False))
    rows = full.metrics
    assert [r["m_steps"] for r in rows] == [42, 42, 42, 3 * 80]
    assert [r["objective"] for r in rows[:3]] == [r["objective"] for r in capped.metrics]
    assert weights_bytes(full.model) != weights_bytes(capped.model)
    # a kill during the final fit (after the last checkpoint, before model.pt) redoes it exactly
    (tmp_path / "full" / "model.pt").unlink()
    resumed = train(few, cfg, run_dir=tmp_path / "full", resume=True)
    assert weights_bytes(resumed.model) == weights_bytes(full.model)
    assert len((tmp_path / "full" / "metrics.csv").read_text().splitlines()) == 1 + 4


def test_the_final_fit_fits_the_mean_by_squared_error_and_the_std_by_the_likelihood(demos, monkeypatch):
    """The gradient reaching the last layer's bias is d loss / d raw output: on the mean's part
    the final fit's loss must be squared error's alone, on the std's part the likelihood's
    alone; EM's M-steps keep the likelihood (eq. 8) and bc's keep squared error."""
    from lga import m_step as m_step_module
    from lga import trainer as trainer_module
    from lga.models import GaussianPolicy, Inputs

    torch.manual_seed(0)
    model = GaussianPolicy(10)
    x = Inputs(torch.randn(64, 8), None, torch.randn(64, 2))
    a = torch.randn(64, 2)
    w = torch.rand(64)

    def bias_grad(kind: str) -> torch.Tensor:
        model.zero_grad()
        m_step_module._loss(model, kind, x, a, w).backward()
        return model.net[-1].bias.grad.clone()

    final, squared, likelihood = bias_grad("mean-mse"), bias_grad("mse"), bias_grad("nll")
    torch.testing.assert_close(final[:2], squared[:2])
    torch.testing.assert_close(final[2:], likelihood[2:])
    assert not torch.allclose(likelihood[:2], squared[:2])  # the two fits do differ here

    kinds: list[str] = []

    def spy(model, opt, weights, data, kind, cfg, generator):
        kinds.append(kind)
        return m_step_module.m_step(model, opt, weights, data, kind, cfg, generator)

    monkeypatch.setattr(trainer_module, "m_step", spy)
    few = demos.subset(20)
    losses = (("lga", "nll", "mean-mse"), ("hard-em", "nll", "mean-mse"), ("bc", "mse", "mse"))
    for method, em, last in losses:
        kinds.clear()
        rows = train(few, tiny(method, iterations=3, step_epochs=7.0, final_fit=True)).metrics
        # every M-step of every restart with the method's loss, then the final fit's
        assert kinds == [em] * (len(kinds) - 1) + [last], method
        assert rows[-1].get("final_fit") == 1, method


def test_the_oracles_fit_the_hidden_labels_one_by_squared_error_one_by_the_likelihood(demos, monkeypatch):
    """oracle and oracle-nll train on the same one-hot hidden labels at every M-step; oracle's
    loss is squared error (the paper's BC), oracle-nll's lga's own, eq. (8)'s likelihood."""
    from lga import trainer as trainer_module
    from lga.m_step import m_step

    seen: list[tuple[str, torch.Tensor]] = []

    def spy(model, opt, weights, data, kind, cfg, generator):
        seen.append((kind, weights.clone()))
        return m_step(model, opt, weights, data, kind, cfg, generator)

    monkeypatch.setattr(trainer_module, "m_step", spy)
    few = demos.subset(20)
    labels = torch.nn.functional.one_hot(torch.from_numpy(few.hidden_assignments).flatten(0, 1), 3).float()
    for method, loss in (("oracle", "mse"), ("oracle-nll", "nll")):
        seen.clear()
        train(few, tiny(method, iterations=3))
        assert [kind for kind, _ in seen] == [loss] * 3, method
        assert all(torch.equal(w, labels) for _, w in seen), method
        with pytest.raises(InputError, match="no assignments"):
            train(few.unlabeled(), tiny(method, iterations=3))


def test_final_fit_changes_nothing_where_the_cap_did_not_bind_without_the_commitment_chain(demos):
    cfg = tiny("hard-em", iterations=2, step_epochs=7.0)  # 80 demos: 164 updates allowed, 80 made
    a, b = train(demos, cfg), train(demos, dataclasses.replace(cfg, final_fit=False))
    assert len(a.metrics) == 2 and weights_bytes(a.model) == weights_bytes(b.model)
    few = train(demos.subset(20), cfg)  # there the cap binds (42 updates): the fit tops the run up
    assert [r["m_steps"] for r in few.metrics] == [42, 42, 2 * 80 - 2 * 42]


def test_with_the_commitment_chain_the_final_fit_runs_at_every_size_on_the_committed_rows(demos, tmp_path):
    # lga's final fit trains the acting policy on lambda times q(c = committed) with the oracle's
    # budget, where the cap did not bind too, and leaves EM as it was
    cfg = tiny("lga", iterations=2, step_epochs=7.0)
    a = train(demos, cfg, run_dir=tmp_path / "run")
    b = train(demos, dataclasses.replace(cfg, final_fit=False))
    assert [r["m_steps"] for r in a.metrics] == [80, 80, 2 * 80] and a.metrics[-1]["final_fit"] == 1
    assert [r["objective"] for r in a.metrics[:2]] == [r["objective"] for r in b.metrics]
    assert weights_bytes(a.model) != weights_bytes(b.model)
    # lambda is inferred under EM's last decoder, kept beside the acting policy and saved with it
    run = load_run(tmp_path / "run")
    assert b.em_decoder is None and weights_bytes(b.scorer) == weights_bytes(b.model)
    assert weights_bytes(a.scorer) == weights_bytes(b.model) == weights_bytes(run.scorer)
    assert weights_bytes(run.model) == weights_bytes(a.model)


def test_restarts_by_default_only_on_small_data():
    from lga.config import SMALL_DATA_AGENT_STEPS, SMALL_DATA_RESTARTS

    cfg = tiny("lga", iterations=2, restart_iterations=1)
    assert cfg.restarts is None
    assert cfg.restart_count(SMALL_DATA_AGENT_STEPS) == SMALL_DATA_RESTARTS
    assert cfg.restart_count(SMALL_DATA_AGENT_STEPS + 1) == 1
    assert dataclasses.replace(cfg, restarts=1).restart_count(10) == 1  # a given count is kept
    small = generate_demonstrations(12, seed=2, env_config=EnvConfig(horizon=10))  # 360 agent-steps
    assert len(train(small, cfg).restart_evidence) == SMALL_DATA_RESTARTS  # chosen by evidence
    assert len(train(small, dataclasses.replace(cfg, restarts=1)).restart_evidence) <= 1
