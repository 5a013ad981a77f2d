"""Watching training (issue 17, items 15 and 16): TensorBoard event files that TensorBoard's own
reader gives back as the scalars of metrics.csv (a resumed run's steps once each), `lga plot RUN`
for one run's learning curves, and a progress bar and closing lines that say what training did.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from lga.cli.main import main
from lga.config import preset_config
from lga.data.generate import generate_demonstrations
from lga.evaluation import label_monitor
from lga.runs import read_metrics
from lga.trainer import train

pytest.importorskip("tensorboard")  # the optional extra: make venv installs it, CI tests it

from lga.monitoring import TensorBoardLog, read_scalars  # noqa: E402

TINY = ["--iterations", "3", "--max-iterations", "none", "--steps-per-iteration", "10", "--hidden", "8",
        "--batch-size", "64", "--restarts", "1"]  # one EM start: the steps the bar and the log count


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return generate_demonstrations(6, seed=2).save(tmp_path_factory.mktemp("mon") / "d.npz")


def same_scalars(run: Path) -> list[str]:
    """TensorBoard's scalars of RUN equal metrics.csv's finite values, step by step; returns the tags."""
    rows = read_metrics(run)
    scalars = read_scalars(run / "tensorboard")
    columns = {k for r in rows for k in r} - {"iteration"}
    assert set(scalars) == {c for c in columns if any(math.isfinite(r.get(c, math.nan)) for r in rows)}
    for column, points in scalars.items():
        want = [(int(r["iteration"]), r[column]) for r in rows if math.isfinite(r.get(column, math.nan))]
        assert [s for s, _ in points] == [s for s, _ in want], column  # each step once, in order
        values, wanted = [v for _, v in points], [w for _, w in want]
        assert values == pytest.approx(wanted, rel=1e-6, abs=1e-30), column  # float32 in the event file
    return sorted(scalars)


def test_tensorboard_holds_the_scalars_of_metrics_csv(tmp_path: Path, data: Path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), *TINY, "--quiet",
                 "--tensorboard"]) == 0
    tags = same_scalars(run)
    assert {"log_evidence", "objective", "switch_rate", "acc_step", "acc_episode", "seconds"} <= set(tags)
    # a --force retrain replaces the old run's event files
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY, "--quiet",
                 "--tensorboard", "--force"]) == 0
    assert "switch_rate" not in same_scalars(run)


def test_the_library_logs_the_same_and_records_the_data_file(tmp_path: Path, data: Path):
    import lga
    from lga.runs import read_run_info

    run = tmp_path / "run"
    lga.train(data, "bc", out=run, tensorboard=True, iterations=2, steps_per_iteration=5, batch_size=64)
    assert "objective" in same_scalars(run)
    assert read_run_info(run)["data"]["path"] == str(data.absolute())  # what --resume reads


def test_a_resumed_run_shows_each_step_once(tmp_path: Path, data: Path):
    from lga.data.dataset import Demonstrations

    demos = Demonstrations.load(data)
    run = tmp_path / "run"
    cfg = preset_config("lga", iterations=5, max_iterations=None, steps_per_iteration=10, batch_size=64,
                        restarts=1)  # one EM start, so stop_after=3 leaves three checkpointed steps
    log = TensorBoardLog(run)
    train(demos, cfg, run_dir=run, monitor=label_monitor(demos), stop_after=3, log=log)
    log.close()
    assert len(read_metrics(run)) == 3
    log = TensorBoardLog(run)
    train(demos, cfg, run_dir=run, resume=True, monitor=label_monitor(demos), log=log)
    log.close()
    assert len(list((run / "tensorboard").glob("*tfevents*"))) == 2
    same_scalars(run)


def test_plot_run_draws_its_learning_curves(tmp_path: Path, data: Path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), *TINY, "--quiet"]) == 0
    capsys.readouterr()
    assert main(["plot", str(run)]) == 0
    out, err = capsys.readouterr()
    png = run / "figures" / "learning_curves.png"
    assert f"wrote {png}" in out and "reproduce" not in out + err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    (run / "metrics.csv").write_text("iteration,objective\n")
    assert main(["plot", str(run)]) == 2
    assert "no EM step recorded yet" in capsys.readouterr().err


def _bar_states(err: str) -> list[tuple[int, int, str]]:
    """(n, total, text) of every state the progress bar drew."""
    states = []
    for s in err.replace("\n", "\r").split("\r"):
        m = re.search(r"\| (\d+)/(\d+) ", s)
        if m:
            states.append((int(m[1]), int(m[2]), s))
    return states


def test_the_progress_bar_counts_what_runs_and_the_report_says_what_was_reached(tmp_path: Path, data: Path,
                                                                               capsys):
    run = tmp_path / "run"
    # EM of at least 3 steps and at most 30 (until the goals settle), M-steps capped at one pass
    # (8 updates) under a budget of 3 x 100: a final fit tops them up
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(run), *TINY,
                 "--max-iterations", "30", "--steps-per-iteration", "100", "--step-epochs", "1"]) == 0
    out, err = capsys.readouterr()
    rows = read_metrics(run)
    em_steps = sum(1 for r in rows if not r.get("final_fit"))
    assert rows[-1].get("final_fit") == 1 and 3 <= em_steps <= 30
    states = _bar_states(err)
    # it never promises more EM steps than ran (the old bar counted to 30 and stopped short)
    assert max(total for _, total, _ in states) == em_steps and states[0][1] == 3, states
    n, total, last = states[-1]
    assert n == total == em_steps and "final fit" in last, last
    report = out.strip().splitlines()
    assert f"in {em_steps} EM steps" in report[0] and "then a final fit of" in report[0], report
    assert "(the final fit's: the mean action's squared error plus the std's" in report[0], report
    assert "nan" not in out and "=" not in out and report[-1].startswith(f"next: lga evaluate {run}")
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(tmp_path / "bc"), *TINY,
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out and "log evidence" not in out and "in 3 iterations" in out, out


def test_no_link_in_a_run_folder_is_written_through(tmp_path: Path, data: Path, capsys):
    run, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    elsewhere.mkdir()
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY, "--quiet"]) == 0
    (run / "figures").symlink_to(elsewhere)
    assert main(["plot", str(run)]) == 2
    assert "is a link" in capsys.readouterr().err
    (run / "tensorboard").symlink_to(elsewhere)
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY, "--quiet",
                 "--tensorboard", "--force"]) == 2
    assert "is a link" in capsys.readouterr().err
    assert not any(elsewhere.iterdir()) and (run / "model.pt").is_file()
