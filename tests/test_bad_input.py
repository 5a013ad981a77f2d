"""Bad input that used to crash (exit 1, "internal error") or pass (issue 17, items 3-13 and 18):
each is now one line on stderr naming the field and the fix, exit code 2, no file changed.

CASES lists every one (tests/catalogue.py counts them with the fault catalogue of
tests/test_faults.py); the tests below run each through the CLI.
"""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import signal
from collections.abc import Callable
from pathlib import Path

import lga_child
import numpy as np
import pytest
import torch
from hostile import dataset_with, snapshot

import lga
import lga.checkpoints
import lga.data.generate
from lga.cli.errors import os_error_message
from lga.cli.main import build_parser, main
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.errors import InputError
from lga.io import temp_files, temp_name
from lga.runs import read_metrics

# One EM start (--restarts 1): these tests count checkpoints and writes of the plain run; small
# data would otherwise get three (restarts are resumed in tests/test_train.py).
TINY = ["--iterations", "2", "--max-iterations", "none", "--steps-per-iteration", "10", "--hidden", "8",
        "--batch-size", "64", "--restarts", "1", "--quiet"]
CASES: list[str] = []  # every bad input of this file, by id


def refuses(capsys, argv: list[str], roots: list[Path], needle: str | None = None) -> str:
    """`lga ARGV` exits 2 with one line on stderr (no traceback) and changes no file."""
    before = snapshot(*roots)
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, f"exit {code}: {err}"
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and "internal error" not in err, err
    if needle is not None:
        assert needle in err, err
    assert snapshot(*roots) == before, "a failing command changed files"
    return err


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    data = generate_demonstrations(6, seed=0).save(root / "d.npz")
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(root / "run"), *TINY]) == 0
    return {"root": root, "data": data, "run": root / "run"}


# ------------------------------------------------------------------ items 3, 4: hand-edited Minari

minari_cases: dict[str, Callable[[Path], None]] = {}


def _meta(key: str, value: object) -> Callable[[Path], None]:
    def change(d: Path) -> None:
        m = json.loads((d / "metadata.json").read_text())
        m[key] = value
        (d / "metadata.json").write_text(json.dumps(m))
    return change


def _lga_meta(key: str, value: object) -> Callable[[Path], None]:
    def change(d: Path) -> None:
        m = json.loads((d / "metadata.json").read_text())
        extra = json.loads(m["lga_metadata"])
        extra[key] = value
        m["lga_metadata"] = json.dumps(extra)
        (d / "metadata.json").write_text(json.dumps(m))
    return change


def _h5_cut(path: str, rows: int | None = None, cols: int | None = None) -> Callable[[Path], None]:
    def change(d: Path) -> None:
        import h5py

        with h5py.File(d / "main_data.hdf5", "r+") as f:
            a = f[path][()]
            del f[path]
            f[path] = a[:rows] if cols is None else a[:, :cols]
    return change


def _truncate(d: Path) -> None:
    f = d / "main_data.hdf5"
    f.write_bytes(f.read_bytes()[:5000])


BOX = {"type": "Box", "dtype": "float32", "shape": [8], "low": [-1e9] * 8, "high": [1e9] * 8}
MINARI = {
    "lga_metadata not JSON": (_meta("lga_metadata", "{nope"), "not valid JSON"),
    "lga_metadata a list": (_meta("lga_metadata", "[1, 2]"), "a JSON object"),
    "lga_metadata 100000 deep": (_meta("lga_metadata", "[" * 100_000 + "]" * 100_000), "nested"),
    "horizon 5": (_lga_meta("horizon", 5), "horizon 5"),
    "horizon -3": (_lga_meta("horizon", -3), "horizon -3"),
    "horizon a string": (_lga_meta("horizon", "25"), "horizon"),
    "observation space a Box": (_meta("observation_space", json.dumps(BOX)), "joint Dict"),
    "total_episodes 999": (_meta("total_episodes", 999), "cannot be read"),
    "an agent's observations cut to 5 columns": (_h5_cut("episode_1/observations/agent_1", cols=5),
                                                 "differ in shape between agents"),
    "episode 2's goals cut to 10 rows": (_h5_cut("episode_2/infos/goals", rows=10), "has 10 rows, not 26"),
    "episode 0's positions cut to 3 rows": (_h5_cut("episode_0/infos/positions", rows=3), "has 3 rows"),
    "an agent's actions cut to 7 rows": (_h5_cut("episode_3/actions/agent_0", rows=7), "has 7 rows"),
    "main_data.hdf5 truncated": (_truncate, "DATASET"),
}
CASES += [f"minari:{k}" for k in MINARI]


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory, base) -> Path:
    pytest.importorskip("minari")
    from lga.data.exchange import to_minari

    root = tmp_path_factory.mktemp("minari")
    to_minari(Demonstrations.load(base["data"]), "lga/base-v0", root=root)
    return root


@pytest.mark.parametrize("name", list(MINARI))
def test_a_hand_edited_minari_dataset_is_one_line(tmp_path: Path, capsys, minari_root: Path, name: str):
    root = tmp_path / "minari"
    shutil.copytree(minari_root, root)
    change, needle = MINARI[name]
    change(root / "lga" / "base-v0" / "data")
    refuses(capsys, ["import", "lga/base-v0", "--from", "minari", "--minari-root", str(root),
                     "--out", str(tmp_path / "o.npz")], [tmp_path], needle)


def test_the_unedited_minari_dataset_imports(tmp_path: Path, minari_root: Path, base):
    assert main(["import", "lga/base-v0", "--from", "minari", "--minari-root", str(minari_root),
                 "--out", str(tmp_path / "o.npz")]) == 0
    back, there = Demonstrations.load(tmp_path / "o.npz"), Demonstrations.load(base["data"])
    assert back.arrays().keys() == there.arrays().keys()


# ------------------------------------------------------------------ item 5: data of another kind

CASES += ["infer: image data, vector run", "infer: discrete data, continuous run",
          "infer: data without positions, relative-goal run"]


def test_infer_refuses_data_of_another_kind(tmp_path: Path, capsys, base):
    d = generate_demonstrations(3, seed=1)
    image = generate_demonstrations(3, seed=1, obs="image").save(tmp_path / "img.npz")
    rng = np.random.default_rng(0)
    discrete = Demonstrations.from_arrays(d.observations, rng.integers(0, 5, d.actions.shape[:3]), d.goals,
                                          positions=d.positions, n_actions=5).save(tmp_path / "disc.npz")
    absolute = Demonstrations.from_arrays(d.observations, d.actions, d.goals).save(tmp_path / "abs.npz")
    for data, needle in ((image, "images (2, 32, 32)"), (discrete, "discrete actions (5)"),
                         (absolute, "goals of 2 as given")):
        argv = ["infer", str(base["run"]), "--data", str(data), "--out", str(tmp_path / "lam.npz")]
        err = refuses(capsys, argv, [tmp_path, base["root"]], needle)
        assert "error: --data: the dataset holds" in err and "decoder reads vectors (8,)" in err, err
        with pytest.raises(InputError, match=r"^data: the dataset holds"):  # the library, the same check
            lga.infer(base["run"], data)


# ------------------------------------------------------------------ items 6, 10: reproduce

GRID = ["--methods", "bc", "--demos", "12", "--seeds", "0", "--eval-episodes", "3", "--no-plot", *TINY]
REPRODUCE_FLAGS = {"--demos 100,,500": ["--demos", "100,,500"], "--demos ,": ["--demos", ","],
                   "--quick --suite dynamic": ["--quick", "--suite", "dynamic"],
                   "--address without ray": ["--backend", "local", "--address", "1.2.3.4:6379"]}
CASES += ["reproduce: grid.json 100000 deep"] + [f"reproduce: {k}" for k in REPRODUCE_FLAGS]


@pytest.mark.parametrize("name", list(REPRODUCE_FLAGS))
def test_contradictory_or_malformed_reproduce_flags_are_refused(tmp_path: Path, capsys, name: str):
    argv = ["reproduce", "--out", str(tmp_path / "R"), *GRID]
    flags = REPRODUCE_FLAGS[name]
    if flags[0] in argv:  # replace the grid's own value
        i = argv.index(flags[0])
        argv[i:i + 2] = flags
    else:
        argv += flags
    refuses(capsys, argv, [tmp_path], flags[0])
    assert not (tmp_path / "R").exists()


def test_a_deeply_nested_grid_log_is_started_afresh(tmp_path: Path, capsys):
    results = tmp_path / "R"
    assert main(["reproduce", "--out", str(results), *GRID]) == 0
    (results / "grid.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(["reproduce", "--out", str(results), *GRID]) == 0, capsys.readouterr().err
    log = json.loads((results / "grid.json").read_text())
    assert isinstance(log, list) and len(log) == 1 and log[0]["grid"]["demos"] == [12]


# ------------------------------------------------------------------ item 7: record's size check

CASES += ["record simple_spread_v3 --episodes 1000000", "record simple_spread_v4 --episodes 1000000"]


@pytest.mark.parametrize("env", ["simple_spread_v3", "simple_spread_v4"])
def test_a_spread_recording_beyond_the_size_cap_is_refused_before_work(tmp_path: Path, capsys, monkeypatch,
                                                                        env: str):
    monkeypatch.setattr("lga.data.record.record", lambda *a, **k: pytest.fail("recorded"))
    refuses(capsys, ["record", "--env", env, "--episodes", "1000000", "--out", str(tmp_path / "s.npz")],
            [tmp_path], "would take")


# ------------------------------------------------------------------ item 8: NaN weights

CASES += ["run: model.pt weights NaN (evaluate)", "run: model.pt weights NaN (infer)",
          "run: model.pt weights inf (render)"]


def test_a_run_with_non_finite_weights_is_refused(tmp_path: Path, capsys, base):
    for value, verb in ((float("nan"), "evaluate"), (float("nan"), "infer"), (float("inf"), "render")):
        run = tmp_path / f"run-{verb}"
        shutil.copytree(base["run"], run)
        state = torch.load(run / "model.pt", weights_only=True)
        first = next(iter(state["model"]))
        state["model"][first] = torch.full_like(state["model"][first], value)
        torch.save(state, run / "model.pt")
        argv = {"evaluate": ["evaluate", str(run), "--episodes", "2"],
                "infer": ["infer", str(run), "--data", str(base["data"]), "--out", str(tmp_path / "l.npz")],
                "render": ["render", str(run), "--out", str(tmp_path / "r.gif")]}[verb]
        refuses(capsys, argv, [tmp_path], f"weight {first} holds NaN or infinite values")


# ------------------------------------------------------------------ items 9, 18: run folders

CASES += ["train: oracle on data without labels leaves no folder", "inspect: a folder with only .lock",
          "evaluate: a dataset file as RUN", "render: a dataset file as RUN", "infer: a dataset file as RUN"]


def test_a_refused_train_leaves_no_folder_and_a_lock_only_folder_reads_empty(tmp_path: Path, capsys, base):
    d = generate_demonstrations(3, seed=0)
    nolabels = Demonstrations.from_arrays(d.observations, d.actions, d.goals, positions=d.positions,
                                          metadata=d.metadata).save(tmp_path / "nolabels.npz")
    refuses(capsys, ["train", "--method", "oracle", "--data", str(nolabels), "--out", str(tmp_path / "t1"),
                     *TINY], [tmp_path], "no assignments")
    assert not (tmp_path / "t1").exists()
    (tmp_path / "t2").mkdir()
    (tmp_path / "t2" / ".lock").write_text("")  # what a kill before the first checkpoint can leave
    assert main(["inspect", str(tmp_path / "t2")]) == 0
    out = capsys.readouterr().out
    assert "t2: empty" in out and "lga train" in out


@pytest.mark.parametrize("verb", ["evaluate", "render", "infer"])
def test_a_dataset_given_as_run_says_so(tmp_path: Path, capsys, base, verb: str):
    argv = {"evaluate": ["evaluate", str(base["data"])],
            "render": ["render", str(base["data"]), "--out", str(tmp_path / "r.gif")],
            "infer": ["infer", str(base["data"]), "--data", str(base["data"]),
                      "--out", str(tmp_path / "l.npz")]}
    err = refuses(capsys, argv[verb], [tmp_path, base["root"]], "is a dataset file, not a run folder")
    assert "Not a directory" not in err and ".lock" not in err


# ------------------------------------------------------------------ item 11: a full disk in torch.save

CASES += ["train: disk full inside torch.save"]


class _FullDisk(io.RawIOBase):
    """A file that takes `room` bytes, then fails as a full disk does."""

    def __init__(self, f, room: int) -> None:
        self.f, self.room = f, room

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        if len(b) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(b)
        return self.f.write(b)


def test_a_full_disk_inside_torch_save_is_one_line_and_resumes(tmp_path: Path, capsys, monkeypatch, base):
    real = lga.checkpoints.atomic_write

    class Full:
        def __init__(self, path, mode="wb"):
            self.inner, self.path = real(path, mode), Path(path)

        def __enter__(self):
            f = self.inner.__enter__()
            return _FullDisk(f, 2000) if self.path.name == "checkpoint.pt" else f

        def __exit__(self, *exc):
            return self.inner.__exit__(*exc)

    monkeypatch.setattr(lga.checkpoints, "atomic_write", Full)
    run = tmp_path / "run"
    argv = ["train", "--method", "lga", "--data", str(base["data"]), "--out", str(run), *TINY]
    err = refuses(capsys, argv, [base["root"]], "the disk is full")
    assert "--resume" in err and "internal error" not in err and not temp_files(tmp_path)
    monkeypatch.setattr(lga.checkpoints, "atomic_write", real)
    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
    assert len(read_metrics(run)) == 2 + 1  # its EM steps and the final fit


# ------------------------------------------------------------------ item 12: OS errors name --out

CASES += ["generate --out in a folder lga may not write", "an OS error on a temporary file"]


def test_an_unwritable_out_is_refused_before_generating(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setattr(lga.data.generate, "generate_demonstrations",
                        lambda *a, **k: pytest.fail("simulated"))
    err = refuses(capsys, ["generate", "--episodes", "5", "--out", "/sys/x.npz"], [tmp_path],
                  "--out /sys/x.npz")
    assert ".tmp" not in err and "cannot write in /sys" in err


def test_an_os_error_names_the_final_file_not_the_temporary_one(tmp_path: Path):
    out = tmp_path / "d.npz"
    args = build_parser().parse_args(["generate", "--out", str(out)])
    e = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / temp_name(out)))
    text = os_error_message(e, args)
    assert text.startswith(f"--out {out}: No space left") and ".tmp" not in text, text


# ------------------------------------------------------------------ item 13: messages

CASES += ["export --minari-root a file", "import --minari-root a file",
          "evaluate --schedule of 10000 entries", "dataset: uint64 action indices", "train: SIGTERM"]


def test_a_minari_root_that_is_a_file(tmp_path: Path, capsys, base):
    pytest.importorskip("minari")
    refuses(capsys, ["export", str(base["data"]), "--to", "minari", "--dataset-id", "lga/x-v0",
                     "--minari-root", str(base["data"])], [tmp_path, base["root"]], "is a file")
    refuses(capsys, ["import", "lga/x-v0", "--from", "minari", "--minari-root", str(base["data"]),
                     "--out", str(tmp_path / "o.npz")], [tmp_path, base["root"]], "is a file")


def test_a_huge_schedule_is_not_echoed_whole(tmp_path: Path, capsys, base):
    schedule = ";".join(f"{t}:0,1,2" for t in range(10_000))
    err = refuses(capsys, ["evaluate", str(base["run"]), "--schedule", schedule], [base["root"]],
                  "--schedule")
    assert len(err) < 600 and "characters" in err, err


def test_uint64_action_indices_print_as_they_are(tmp_path: Path, capsys, base):
    d = Demonstrations.load(base["data"])
    arrays = {k: v for k, v in d.arrays().items()}
    arrays["actions"] = np.full(d.actions.shape[:3], 2**64 - 1, dtype=np.uint64)
    path = dataset_with(tmp_path / "u.npz", arrays, n_actions=5, format_version=2)
    err = refuses(capsys, ["inspect", str(path)], [tmp_path], "18446744073709551615")
    assert "-9223372036854775808" not in err


def test_sigterm_is_one_line_exit_143_and_resumes(tmp_path: Path, base):
    run = tmp_path / "run"
    argv = ["train", "--method", "lga", "--data", str(base["data"]), "--out", str(run), "--iterations", "4",
            "--max-iterations", "none", "--steps-per-iteration", "10", "--hidden", "8", "--restarts", "1",
            "--quiet"]
    proc = lga_child.start(argv, tmp_path, "term", pause_at=(6, 60.0))  # in its 3rd checkpoint's write
    metrics = run / "metrics.csv"
    deadline = 600
    while deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) == 3):
        deadline -= 1
        proc.join(0.1)
    os.kill(proc.pid, signal.SIGTERM)
    proc.join()
    err = proc.err.read_text()
    assert proc.exitcode == 143 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "lga train: terminated" in err and "--resume" in err
    assert not temp_files(tmp_path) and len(read_metrics(run)) == 2
    code, _, err = lga_child.run(["train", "--out", str(run), "--resume", "--quiet"], tmp_path, "resume")
    assert code == 0 and (run / "model.pt").is_file(), err
    assert [int(r["iteration"]) for r in read_metrics(run)][:4] == [1, 2, 3, 4]


def test_every_case_is_listed_once():
    assert len(CASES) == len(set(CASES))
