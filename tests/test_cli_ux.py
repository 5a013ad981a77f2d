"""The command line on the happy path (issue 17, items 17 and 19): `--help` without torch,
`--version` with the commit, a mistyped option or verb named with the fix, `--resume` that reads
the run's own method and data (the hint `lga inspect` prints works as printed), render's GIF
name, the Minari hint that works as printed, and the extra that installs mpe2.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

import lga
from lga.cli.main import main
from lga.config import preset_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.evaluation import label_monitor
from lga.runs import read_metrics
from lga.trainer import train
from lga.version import COMMIT_FILE, build_commit, git_commit

REPO = Path(__file__).resolve().parents[1]
TINY = ["--iterations", "2", "--max-iterations", "none", "--steps-per-iteration", "10", "--hidden", "8",
        "--batch-size", "64", "--restarts", "1", "--quiet"]  # one EM start: the plain run's checkpoints


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return generate_demonstrations(5, seed=4).save(tmp_path_factory.mktemp("ux") / "d.npz")


def test_building_the_parser_imports_no_torch():
    code = ("import sys\nfrom lga.cli.main import build_parser\nbuild_parser()\n"
            "heavy = [m for m in ('torch', 'numba', 'scipy', 'matplotlib') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert child.returncode == 0, child.stderr
    child = subprocess.run([sys.executable, "-m", "lga.cli", "--help"], capture_output=True, text=True,
                           timeout=120)
    assert child.returncode == 0 and "reproduce" in child.stdout and "--version" in child.stdout


def _head() -> str | None:
    top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=REPO, capture_output=True,
                         text=True)
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != REPO:
        return None
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return head.stdout.strip()


def test_version_prints_the_version_and_the_commit(capsys, monkeypatch):
    head = _head()
    if head is None:
        pytest.skip("not a git checkout of lga")
    assert git_commit().removesuffix("-dirty") == head  # this checkout's commit, not "unknown"
    assert main(["--version"]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"lga {lga.__version__} (commit {head}") and out.endswith(")"), out


def test_a_built_wheel_names_the_commit_it_was_built_from(tmp_path: Path, monkeypatch):
    (tmp_path / "lga").mkdir()
    (tmp_path / "lga" / COMMIT_FILE).write_text("0123abc\n")
    import importlib.resources

    monkeypatch.setattr(importlib.resources, "files", lambda package: tmp_path / "lga")
    assert build_commit() == "0123abc"


@pytest.mark.parametrize("argv, needle", [
    (["train", "--metod", "lga", "--data", "d", "--out", "r"],
     "lga train: error: unrecognized option --metod (did you mean --method?)"),
    (["train", "--method", "lga", "--data", "d", "--out", "r", "--itrations", "3"],
     "unrecognized option --itrations (did you mean --iterations"),
    (["evaluate", "r", "--episods", "3"],
     "lga evaluate: error: unrecognized option --episods (did you mean --episodes?)"),
    (["evaluate", "r", "--zzzz"], "unrecognized option --zzzz; see `lga evaluate --help`"),
    (["trian", "--out", "r"], "lga: error: unknown command 'trian' (did you mean train?)"),
])
def test_a_typo_names_the_verb_and_the_closest_option(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_abbreviations_and_negative_numbers_are_not_typos(capsys):
    assert main(["evaluate", "r", "--episodes", "-3"]) == 2  # a bad value, not an unknown option
    err = capsys.readouterr().err
    assert "must be at least 1" in err and "unrecognized" not in err
    assert main(["train", "--meth", "lga", "--out", "r"]) == 2  # --meth: argparse's abbreviation of --method
    assert "unrecognized" not in capsys.readouterr().err


def test_resume_reads_method_data_and_settings_from_the_run(tmp_path: Path, data: Path, capsys):
    demos = Demonstrations.load(data)
    cfg = preset_config("lga", iterations=4, max_iterations=None, steps_per_iteration=10, batch_size=64,
                        threads=1, restarts=1)  # one EM start, so stop_after=2 leaves a checkpoint
    train(demos, cfg, run_dir=tmp_path / "whole", data_path=data, monitor=label_monitor(demos))
    run = tmp_path / "run"
    train(demos, cfg, run_dir=run, stop_after=2, data_path=data, monitor=label_monitor(demos))  # interrupted
    assert main(["inspect", str(run)]) == 0
    out = capsys.readouterr().out
    hint = out[out.index("continue with `") + len("continue with `"):].split("`")[0]
    assert hint == f"lga train --out {run} --resume", out
    assert main(shlex.split(hint)[1:] + ["--quiet"]) == 0  # the hint, as printed
    def rows(folder: Path) -> str:  # the metrics but the seconds, NaN comparing equal
        return repr([{k: v for k, v in r.items() if k != "seconds"} for r in read_metrics(folder)])
    assert rows(run) == rows(tmp_path / "whole")  # resumed exactly, with the run's own settings
    assert main(["train", "--out", str(tmp_path / "new")]) == 2
    assert "--method and --data: required to start a run" in capsys.readouterr().err


def test_resume_says_where_the_runs_data_went(tmp_path: Path, data: Path, capsys):
    moved = tmp_path / "d.npz"
    moved.write_bytes(data.read_bytes())
    cfg = preset_config("lga", iterations=3, max_iterations=None, steps_per_iteration=10, threads=1)
    train(Demonstrations.load(moved), cfg, run_dir=tmp_path / "run", stop_after=1, data_path=moved)
    moved.unlink()
    assert main(["train", "--out", str(tmp_path / "run"), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"the run was trained on {moved}, which is not there now; pass --data" in err, err


def test_render_refuses_a_name_that_is_not_a_gif(tmp_path: Path, data: Path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY]) == 0
    assert main(["render", str(run), "--out", str(tmp_path / "x.png")]) == 2
    assert "give a name ending in .gif" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


def test_the_minari_hint_works_as_printed(tmp_path: Path, data: Path, capsys):
    pytest.importorskip("minari")
    root = tmp_path / "my datasets"
    assert main(["export", str(data), "--to", "minari", "--dataset-id", "lga/ux-v0", "--minari-root",
                 str(root)]) == 0
    hint = capsys.readouterr().out.split("load it with ", 1)[1].strip()
    assert shlex.split(hint)[:2] == [f"MINARI_DATASETS_PATH={root}", "python"], hint
    env = {k: v for k, v in os.environ.items() if k != "MINARI_DATASETS_PATH"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # python: this venv's
    child = subprocess.run(["bash", "-c", hint], env=env, capture_output=True, text=True, timeout=120)
    assert child.returncode == 0, child.stderr  # minari.load_dataset raises where it finds nothing


def test_record_without_mpe2_names_the_extra(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setattr("lga.data.spread.mpe2_version", lambda: "")
    assert main(["record", "--env", "simple_spread_v3", "--episodes", "2",
                 "--out", str(tmp_path / "s.npz")]) == 2
    assert "pip install 'lga[mpe2]'" in capsys.readouterr().err
