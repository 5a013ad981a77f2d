"""Fault injection: nothing a user does leaves a run that lies (issue 8).

- A catalogue of bad inputs (options, hostile dataset files, damaged run and results folders,
  paths the OS refuses), each run through the CLI: exit code 2, one line on stderr, no
  traceback, every file that was there unchanged by hash.
- kill -9 at seeded random points of generate / train / reproduce (by time, and at exact
  points of the file writes): no half-written file under a final name, no temporary file left
  after the next run, and the resumed result bit-identical to an uninterrupted one.
- Locks: two trains on one folder, two reproduce sharing one grid (each cell trained once).
- Processes: pool workers die with their parent; Ctrl-C exits 130 with the resume hint; a
  closed stdout is quiet; a full disk is one line.
- Bombs: a 3 GB zip entry in 3 MB, a 2.2 TiB .npy header and others refused in < 1 s and
  < 100 MB.

Commands run in children forked from a warm server (tests/lga_child.py), so each costs
milliseconds of start-up instead of seconds; kill -9 is a real SIGKILL of a real process.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tracemalloc
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lga_child
import numpy as np
import pytest
import torch
from hostile import (
    dataset_with,
    dataset_zip,
    deflate_zeros,
    entries_of,
    npy,
    npy_header,
    raw_zip,
    snapshot,
)

from lga.checkpoints import load_checkpoint, load_model_state
from lga.cli.common import json_safe
from lga.cli.main import main
from lga.config import ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.errors import InputError
from lga.io import temp_files
from lga.lock import owner
from lga.runs import EMPTY, FINISHED, INTERRUPTED, read_metrics, read_run_info, run_state
from lga.trainer import train

# One EM start (--restarts 1): the kill points count the plain run's checkpoints and writes; small
# data would otherwise get three (restarts are resumed in tests/test_train.py).
TINY = ["--iterations", "2", "--steps-per-iteration", "10", "--hidden", "16", "--batch-size", "128",
        "--restarts", "1", "--quiet"]
GRID = ["--methods", "bc", "--demos", "12", "--seeds", "0", "--eval-episodes", "5", "--no-plot", *TINY]
CATALOGUE: list[str] = []  # ids of every distinct bad input (the count is asserted below)


# ------------------------------------------------------------------------------------- fixtures


@dataclass
class Base:
    root: Path
    data: Path  # a good dataset, 12 episodes
    demos: Demonstrations
    run: Path  # a finished lga run (hidden 16)
    run32: Path  # a finished lga run of another shape (hidden 32)
    bc: Path  # a finished bc run
    results: Path  # a finished one-cell grid (GRID)
    data1: Path  # a format-1 file (written by an older lga)
    demos1: Demonstrations


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    root = tmp_path_factory.mktemp("base")
    demos = generate_demonstrations(12, seed=3)
    data = demos.save(root / "d.npz")
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(root / "run"), *TINY]) == 0
    assert main(["train", "--method", "lga", "--data", str(data), "--out", str(root / "run32"), *TINY,
                 "--hidden", "32"]) == 0
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(root / "bc"), *TINY]) == 0
    assert main(["reproduce", "--out", str(root / "R"), *GRID]) == 0
    data1 = Path(shutil.copy(Path(__file__).parent / "data" / "v1_seed7.npz", root / "d1.npz"))
    return Base(root, data, demos, root / "run", root / "run32", root / "bc", root / "R", data1,
                Demonstrations.load(data1))


def refuses(capsys, argv: list[str], roots: list[Path], needle: str | None = None) -> str:
    """`lga ARGV` exits 2 with one line on stderr (no traceback) and changes no file."""
    before = snapshot(*roots)
    code = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, f"exit {code}: {err}"
    assert len(lines) == 1 and "Traceback" not in err, err
    if needle is not None:
        assert needle in err, err
    assert snapshot(*roots) == before, "a failing command changed files"
    return err


# --------------------------------------------------------------------- catalogue 1: option values

# (verb and its required arguments, option, bad values); the files named need not exist, as a
# value is refused while the command line is parsed.
INT, FLOAT = ("x", "1.5", "", "1e3", "0x10"), ("x", "nan", "inf", "-inf", "", "1,2")
OPTION_CASES: list[tuple[list[str], str, tuple[str, ...]]] = [
    (["generate", "--out", "o.npz"], "--episodes", (*INT, "0", "-5", "1000001", str(10**12))),
    (["generate", "--out", "o.npz"], "--seed", (*INT, "-1", str(2**32), str(2**64))),
    (["generate", "--out", "o.npz"], "--agents", (*INT, "1", "0", "51", "10000")),
    (["generate", "--out", "o.npz"], "--goals", ("x", "0", "65")),
    (["generate", "--out", "o.npz"], "--horizon", ("x", "0", "1001")),
    (["generate", "--out", "o.npz"], "--noise", (*FLOAT, "-0.1", "11")),
    (["generate", "--out", "o.npz"], "--dt", ("0", "-1", "2", "nan")),
    (["generate", "--out", "o.npz"], "--damping", ("-0.5", "1", "nan")),
    (["generate", "--out", "o.npz"], "--mass", ("0", "-1", "inf")),
    (["generate", "--out", "o.npz"], "--arena", ("0", "-3")),
    (["generate", "--out", "o.npz"], "--kp", ("-1", "nan")),
    (["generate", "--out", "o.npz"], "--threads", ("0", "257", "x")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--iterations", (*INT, "0", "100001")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--steps-per-iteration", ("0", "x")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--lr", ("0", "-1", "nan", "11")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--batch-size", ("0", str(2**21))),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--tol", ("0", "-1e-4", "nan")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--hidden", ("-4", "0", "4097")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--layers", ("0", "9")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--min-std", ("0", "-1")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--seed", ("-1", str(2**64))),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--max-epochs-per-iteration", ("0",)),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--posterior", ("x", "STEP")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--covariance", ("tri",)),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--device", ("tpu",)),
    (["train", "--data", "d", "--out", "r"], "--method", ("gail", "")),
    (["train", "--method", "lga", "--data", "d", "--out", "r"], "--preset", ("fast",)),
    (["evaluate", "r"], "--episodes", ("0", "100001", "x")),
    (["evaluate", "r"], "--seed", ("-1", str(2**33))),
    (["render", "r", "--out", "g.gif"], "--seed", ("-3",)),
    (["reproduce", "--out", "R"], "--workers", ("0", "257")),
    (["reproduce", "--out", "R"], "--seeds", ("-2000", "0,0", "x", ",", str(2**32))),
    (["reproduce", "--out", "R"], "--demos", ("0", "100,100", "1000001")),
    (["reproduce", "--out", "R"], "--methods", ("bc,gail", "bc,bc")),
    (["reproduce", "--out", "R"], "--presets", ("fast",)),
    (["reproduce", "--out", "R"], "--eval-episodes", ("0",)),
    (["reproduce", "--out", "R"], "--lr", ("-1",)),
    (["demo"], "--workers", ("0",)),
]
OPTION_PARAMS = [pytest.param(argv, flag, v, id=f"{argv[0]}{flag}={v!r}")
                 for argv, flag, values in OPTION_CASES for v in values]
CATALOGUE += [p.id for p in OPTION_PARAMS]
OTHER_ARGS = [
    pytest.param(["train", "--method", "lga", "--data", "d", "--out", "r", "--resume", "--force"],
                 id="resume+force"),
    pytest.param(["generate"], id="generate-no-out"),
    pytest.param([], id="no-verb"),
    pytest.param(["fly"], id="unknown-verb"),
    pytest.param(["reproduce", "--out", "R", "--methods", "bc", "--seeds", ",".join(map(str, range(1001)))],
                 id="1001-seeds"),
]
CATALOGUE += [p.id for p in OTHER_ARGS]


@pytest.mark.parametrize("argv, flag, value", OPTION_PARAMS)
def test_bad_option_value(tmp_path: Path, capsys, monkeypatch, argv, flag, value):
    monkeypatch.chdir(tmp_path)
    refuses(capsys, [*argv, f"{flag}={value}"], [tmp_path], needle=flag if value else None)


@pytest.mark.parametrize("argv", OTHER_ARGS)
def test_bad_command_line(tmp_path: Path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    refuses(capsys, argv, [tmp_path])


def test_sizes_beyond_the_caps_are_refused_before_work(tmp_path: Path, capsys, base: Base):
    out = str(tmp_path / "o.npz")
    refuses(capsys, ["generate", "--out", out, "--episodes", "1000000", "--horizon", "1000"], [tmp_path],
            "over the 2 GiB")
    refuses(capsys, ["generate", "--out", out, "--episodes", "1000000", "--agents", "32", "--goals", "64"],
            [tmp_path], "over the 2 GiB")
    refuses(capsys, ["reproduce", "--out", str(tmp_path / "R"), "--demos", "1000000"], [tmp_path], "--demos")
    CATALOGUE.extend(["episodes x horizon", "episodes x agents", "grid demos size"])


# -------------------------------------------------------------------- catalogue 2: dataset files


def _good_arrays(d: Demonstrations) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in d.arrays().items()}


def _with(change: Callable[[dict[str, np.ndarray]], Any], v1: bool = False,
          **extra: Any) -> Callable[[Path, Base], Path]:
    """The base dataset (format 2, or with `v1` the format-1 one) with its arrays changed."""
    def make(path: Path, b: Base) -> Path:
        arrays = _good_arrays(b.demos1 if v1 else b.demos)
        change(arrays)
        return dataset_with(path, arrays, **{"format_version": 1 if v1 else 2, **extra})
    return make


def _meta(change: Callable[[dict[str, Any]], Any] | None = None, raw: bytes | None = None,
          v1: bool = False) -> Callable[[Path, Base], Path]:
    def make(path: Path, b: Base) -> Path:
        entries = entries_of(b.data1 if v1 else b.data)
        if raw is not None:
            entries["metadata.json"] = raw
        else:
            meta = json.loads(entries["metadata.json"])
            out = change(meta) if change is not None else None
            entries["metadata.json"] = json.dumps(meta if out is None else out).encode()
        return dataset_zip(path, entries)
    return make


def _entries(change: Callable[[dict[str, bytes]], Any], method: int = zipfile.ZIP_DEFLATED) -> Callable:
    def make(path: Path, b: Base) -> Path:
        entries = entries_of(b.data)
        change(entries)
        return dataset_zip(path, entries, method)
    return make


def _bytes(make_bytes: Callable[[bytes], bytes]) -> Callable[[Path, Base], Path]:
    def make(path: Path, b: Base) -> Path:
        path.write_bytes(make_bytes(b.data.read_bytes()))
        return path
    return make


def _npy_entry(name: str, data: bytes) -> Callable[[Path, Base], Path]:
    return _entries(lambda e: e.__setitem__(name, data))


def _set(name: str, value: Any) -> Callable[[dict[str, np.ndarray]], None]:
    return lambda a: a.__setitem__(name, value)


def _poke(name: str, index: tuple, value: Any, dtype: Any = None) -> Callable[[dict[str, np.ndarray]], None]:
    def change(a: dict[str, np.ndarray]) -> None:
        if dtype is not None:
            a[name] = a[name].astype(dtype)
        a[name][index] = value
    return change


def _del(name: str) -> Callable[[dict], None]:
    return lambda a: a.pop(name)


def _special(kind: str) -> Callable[[Path, Base], Path]:
    def make(path: Path, b: Base) -> Path:
        if kind == "folder":
            path.mkdir()
        elif kind == "fifo":
            os.mkfifo(path)
        elif kind == "loop":
            os.symlink(path, path)
        elif kind == "devnull":
            return Path(os.devnull)
        elif kind == "sparse":  # 3 GiB of holes: refused on its size, never read
            with open(path, "wb") as f:
                f.truncate(3 * 1024**3)
        return path
    return make


def _rng(seed: int) -> random.Random:
    return random.Random(seed)


OBS = "observations"
DATASETS: dict[str, Callable[[Path, Base], Path]] = {
    "missing": lambda p, b: p,
    "empty-file": _bytes(lambda g: b""),
    "text-file": _bytes(lambda g: b"episode,step,x\n1,2,3\n"),
    "random-bytes": _bytes(lambda g: bytes(_rng(1).getrandbits(8) for _ in range(4096))),
    "npy-not-npz": _bytes(lambda g: npy(np.zeros(3, np.float32))),
    "pickle-file": _bytes(lambda g: b"\x80\x04\x95cos\nsystem\n(S'touch pwned'\ntR."),
    "folder": _special("folder"),
    "fifo": _special("fifo"),
    "symlink-loop": _special("loop"),
    "dev-null": _special("devnull"),
    "sparse-3GiB": _special("sparse"),
    **{f"truncated-{f:.2f}": _bytes(lambda g, f=f: g[:int(len(g) * f)])
       for f in (0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999)},
    **{f"byte-flip-{i}": _bytes(lambda g, i=i: (lambda at: g[:at] + bytes([g[at] ^ 0x5A]) + g[at + 1:])(
        _rng(100 + i).randrange(len(g)))) for i in range(16)},
    "no-metadata": _entries(lambda e: e.pop("metadata.json")),
    "metadata-not-json": _meta(raw=b"{episodes: 12"),
    "metadata-list": _meta(raw=b"[1, 2, 3]"),
    "metadata-int": _meta(raw=b"7"),
    "metadata-string": _meta(raw=b'"hello"'),
    "metadata-null": _meta(raw=b"null"),
    "metadata-binary": _meta(raw=bytes(range(256))),
    "metadata-100000-deep": _meta(raw=b"[" * 100_000 + b"]" * 100_000),
    "metadata-40-deep": _meta(lambda m: m.__setitem__("x", json.loads("[" * 40 + "]" * 40))),
    "metadata-2MiB": _meta(lambda m: m.__setitem__("pad", "x" * (2 * 1024**2))),
    "metadata-NaN": _meta(raw=b'{"format_version": 1, "noise": NaN}'),
    "metadata-Infinity": _meta(raw=b'{"format_version": 1, "seed": Infinity}'),
    "env-int": _meta(lambda m: m.__setitem__("env", 3)),
    "env-list": _meta(lambda m: m.__setitem__("env", [3, 3])),
    "env-n_agents-str": _meta(lambda m: m["env"].__setitem__("n_agents", "3")),
    "env-n_agents-bool": _meta(lambda m: m["env"].__setitem__("n_agents", True)),
    "env-n_agents-float": _meta(lambda m: m["env"].__setitem__("n_agents", 3.5)),
    "env-n_agents-4": _meta(lambda m: m["env"].__setitem__("n_agents", 4)),
    "env-n_goals-5": _meta(lambda m: m["env"].__setitem__("n_goals", 5)),
    "env-horizon-24": _meta(lambda m: m["env"].__setitem__("horizon", 24)),
    "env-dt-str": _meta(lambda m: m["env"].__setitem__("dt", "fast")),
    "env-dt-null": _meta(lambda m: m["env"].__setitem__("dt", None)),
    "env-mass-object": _meta(lambda m: m["env"].__setitem__("mass", {"kg": 1})),
    "env-horizon-negative": _meta(lambda m: m["env"].__setitem__("horizon", -1)),
    "env-goals-lt-agents": _meta(lambda m: m["env"].update(n_goals=2)),
    "episodes-str": _meta(lambda m: m.__setitem__("episodes", "12")),
    "episodes-11": _meta(lambda m: m.__setitem__("episodes", 11)),
    "episodes-0": _meta(lambda m: m.__setitem__("episodes", 0)),
    "format-version-3": _meta(lambda m: m.__setitem__("format_version", 3)),
    "format-version-1-of-format-2-arrays": _meta(lambda m: m.__setitem__("format_version", 1)),
    "v1-format-version-2": _meta(lambda m: m.__setitem__("format_version", 2), v1=True),
    "v1-format-version-3": _meta(lambda m: m.__setitem__("format_version", 3), v1=True),
    "format-version-str": _meta(lambda m: m.__setitem__("format_version", "1")),
    "format-version-missing": _meta(lambda m: m.pop("format_version")),
    "sha256-missing": _meta(lambda m: m.pop("sha256")),
    "sha256-int": _meta(lambda m: m.__setitem__("sha256", 12)),
    "sha256-wrong": _meta(lambda m: m.__setitem__("sha256", "0" * 64)),
    "expert-str": _meta(lambda m: m.__setitem__("expert", "pd")),
    "expert-kp-str": _meta(lambda m: m["expert"].__setitem__("kp", "high")),
    "versions-list": _meta(lambda m: m.__setitem__("versions", ["1"])),
    "seed-str": _meta(lambda m: m.__setitem__("seed", "0")),
    "noise-str": _meta(lambda m: m.__setitem__("noise", "0.1")),
    "arrays-int": _meta(lambda m: m.__setitem__("arrays", 5)),
    "arrays-shape-str": _meta(lambda m: m["arrays"]["actions"].__setitem__("shape", "12x25")),
    "evaluation-only-str": _meta(lambda m: m.__setitem__("evaluation_only", "assignments")),
    "obs-object-pickle": _with(_set(OBS, np.array([[[[os.system]]]], dtype=object))),
    "obs-structured": _with(_set(OBS, np.zeros((12, 25, 3, 8), dtype=[("a", "<f4")]))),
    "obs-unicode": _with(_set(OBS, np.full((12, 25, 3, 8), "x"))),
    "obs-complex": _with(lambda a: a.__setitem__(OBS, a[OBS].astype(np.complex64))),
    "obs-bool": _with(lambda a: a.__setitem__(OBS, a[OBS] > 0)),
    "obs-int32": _with(lambda a: a.__setitem__(OBS, a[OBS].astype(np.int32))),
    "obs-datetime": _with(_set(OBS, np.zeros((12, 25, 3, 8), dtype="datetime64[s]"))),
    "obs-1e300-float64": _with(_poke(OBS, (0, 0, 0, 0), 1e300, np.float64)),
    "obs-4e38-float64": _with(_poke(OBS, (3, 1, 2, 5), 4e38, np.float64)),
    "obs-nan": _with(_poke(OBS, (1, 2, 0, 3), np.nan)),
    "actions-nan": _with(_poke("actions", (0, 0, 0, 0), np.nan)),
    "actions-inf": _with(_poke("actions", (5, 5, 1, 1), np.inf)),
    "goals-neg-inf": _with(_poke("goals", (2, 3, 1, 0), -np.inf)),
    "rewards-nan": _with(_poke("rewards", (0, 0, 0), np.nan)),
    "obs-3d": _with(lambda a: a.__setitem__(OBS, a[OBS][0])),
    "v1-obs-D-7": _with(lambda a: a.__setitem__(OBS, a[OBS][..., :7]), v1=True),
    "v1-obs-5d": _with(lambda a: a.__setitem__(OBS, a[OBS][..., None]), v1=True),
    "v1-obs-uint8": _with(lambda a: a.__setitem__(OBS, a[OBS].astype(np.uint8)), v1=True),
    "v1-actions-3-dims": _with(lambda a: a.__setitem__("actions", np.tile(a["actions"], 2)[..., :3]),
                               v1=True),
    "v1-goals-3d-points": _with(lambda a: a.__setitem__("goals", np.tile(a["goals"], 2)[..., :3]), v1=True),
    "v1-nan": _with(_poke(OBS, (1, 2, 0, 3), np.nan), v1=True),
    "obs-H-steps": _with(lambda a: a.__setitem__(OBS, a[OBS][:, :25])),
    "obs-fewer-agents": _with(lambda a: a.__setitem__(OBS, a[OBS][:, :, :2])),
    "positions-shape": _with(lambda a: a.__setitem__("positions", a["positions"][:, :25])),
    "positions-nan": _with(_poke("positions", (0, 25, 1, 0), np.nan)),
    "features-wrong-steps": _with(lambda a: a.__setitem__("features", a["positions"][:, :25])),
    "lengths-0": _with(lambda a: a.__setitem__("lengths", np.zeros(12, np.int64))),
    "lengths-26": _with(lambda a: a.__setitem__("lengths", np.full(12, 26))),
    "lengths-float": _with(lambda a: a.__setitem__("lengths", np.full(12, 25.0))),
    "lengths-short-flags-late": _with(lambda a: a.__setitem__("lengths", np.full(12, 20))),
    "terminations-at-step-0": _with(_poke("terminations", (3, 0, 1), True)),
    "terminations-int8": _with(lambda a: a.__setitem__("terminations", a["terminations"].astype(np.int8))),
    "truncations-none": _with(lambda a: a.__setitem__("truncations", np.zeros_like(a["truncations"]))),
    "terminations-shape": _with(lambda a: a.__setitem__("terminations", a["terminations"][:, :24])),
    "actions-discrete-no-n_actions": _with(lambda a: a.__setitem__("actions",
                                                                  np.zeros((12, 25, 3), np.int64))),
    "actions-discrete-bad-n_actions": _with(lambda a: a.__setitem__("actions", np.full((12, 25, 3), 7)),
                                            n_actions=5),
    "n_actions-str": _meta(lambda m: m.__setitem__("n_actions", "5")),
    "actions-fewer-episodes": _with(lambda a: a.__setitem__("actions", a["actions"][:11])),
    "goals-fewer-steps": _with(lambda a: a.__setitem__("goals", a["goals"][:, :24])),
    "goals-3d-points": _with(lambda a: a.__setitem__("goals", np.tile(a["goals"], 2)[..., :3])),
    "K-0": _with(lambda a: a.update(goals=a["goals"][:, :, :0]) or a.pop("assignments")),
    "N-1": _with(lambda a: a.update(observations=a[OBS][:, :, :1, :4], actions=a["actions"][:, :, :1],
                                   rewards=a["rewards"][:, :, :1], assignments=a["assignments"][:, :, :1])),
    "M-0": _with(lambda a: a.update({k: v[:0] for k, v in a.items()})),
    "H-0": _with(lambda a: a.update({k: v[:, :0] for k, v in a.items()})),
    "assignments-3": _with(_poke("assignments", (0, 0, 0), 3)),
    "assignments-neg": _with(_poke("assignments", (4, 4, 2), -1)),
    "assignments-float": _with(lambda a: a.__setitem__("assignments", a["assignments"].astype(np.float32))),
    "assignments-uint64-huge": _with(_poke("assignments", (0, 0, 0), 2**63, np.uint64)),
    "assignments-shape": _with(lambda a: a.__setitem__("assignments", a["assignments"][:, :, :2])),
    "rewards-shape": _with(lambda a: a.__setitem__("rewards", a["rewards"][..., None])),
    "no-observations": _with(_del(OBS)),
    "no-actions": _with(_del("actions")),
    "no-goals": _with(_del("goals")),
    "npy-bad-magic": _npy_entry("actions.npy", b"\x93NUMPX\x01\x00" + bytes(200)),
    "npy-version-3": _npy_entry("actions.npy", npy_header((12, 25, 3, 2), version=(3, 0))),
    "npy-header-2.2TiB": _npy_entry("actions.npy", npy_header((300_000_000_000,), "<f8") + bytes(64)),
    "npy-header-1GiB": _npy_entry("actions.npy", npy_header((2**28,)) + bytes(64)),  # allocatable: a lie
    "npy-header-negative-shape": _npy_entry("actions.npy", npy_header((-1, 25, 3, 2)) + bytes(64)),
    "npy-header-garbage": _npy_entry("actions.npy", npy_header((), raw="{'descr': os.system}")),
    "npy-header-not-dict": _npy_entry("actions.npy", npy_header((), raw="[1, 2, 3]")),
    "npy-header-object-descr": _npy_entry("actions.npy", npy_header((12, 25, 3, 2), "|O") + bytes(4800)),
    # object pointers of exactly the declared size: only the dtype check stands between them and numpy
    "npy-object-exact-size": _npy_entry("actions.npy", npy_header((12, 25, 3, 2), "|O") + b"A" * 14400),
    "npy-shorter-than-header": _npy_entry("actions.npy", npy_header((12, 25, 3, 2)) + bytes(100)),
    "npy-longer-than-header": _npy_entry("actions.npy", npy_header((12, 25, 3, 1)) + bytes(12 * 25 * 3 * 8)),
    "npy-header-only": _npy_entry("actions.npy", npy_header((12, 25, 3, 2))),
    "npy-huge-header-length": _npy_entry("actions.npy", b"\x93NUMPY\x02\x00" + (2**31).to_bytes(4, "little")),
    "entry-lzma": _entries(lambda e: None, method=zipfile.ZIP_LZMA),
    "entry-bzip2": _entries(lambda e: None, method=zipfile.ZIP_BZIP2),
    "100-entries": _entries(lambda e: e.update({f"pad{i}.bin": b"x" for i in range(100)})),
}


def _duplicate_entry(path: Path, b: Base) -> Path:
    entries = entries_of(b.data)
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        with pytest.warns(UserWarning):  # zipfile warns, and writes it anyway
            zf.writestr("actions.npy", npy(np.zeros((12, 25, 3, 2), np.float32)))
    return path


def _encrypted(path: Path, b: Base) -> Path:
    entries = [(n, zlib.compress(d)[2:-4], 8, len(d), zlib.crc32(d)) for n, d in entries_of(b.data).items()]
    path.write_bytes(raw_zip(entries, flags=0x1))
    return path


def _crc_mismatch(path: Path, b: Base) -> Path:
    entries = [(n, d, 0, len(d), zlib.crc32(d) ^ (1 if n == "goals.npy" else 0))
               for n, d in entries_of(b.data).items()]
    path.write_bytes(raw_zip(entries))
    return path


def _bomb(name: str, zeros: int, declared: int | None = None, header: tuple[int, ...] | None = None,
          descr: str = "<f4") -> Callable[[Path, Base], Path]:
    """`name` as a deflated entry of a .npy header (or nothing) and `zeros` zero bytes, declaring
    the header and `declared` bytes of data uncompressed (by default the truth); the other
    entries are the good ones."""
    def make(path: Path, b: Base) -> Path:
        head = npy_header(header, descr) if header is not None else b""
        stream, crc = deflate_zeros(head, zeros)
        size = len(head) + (zeros if declared is None else declared)
        good = [(n, zlib.compress(d, 9)[2:-4], 8, len(d), zlib.crc32(d))
                for n, d in entries_of(b.data).items() if n != name]
        path.write_bytes(raw_zip([*good, (name, stream, 8, size, crc)]))
        return path
    return make


GiB = 1024**3
DATASETS.update({
    "duplicate-entry": _duplicate_entry,
    "encrypted-entries": _encrypted,
    "crc-mismatch": _crc_mismatch,
    "zip-bomb-3GB-npy": _bomb("actions.npy", 3_000_000_000 - 128, header=(750_000_000 - 32,)),
    "zip-bomb-3GB-metadata": _bomb("metadata.json", 3_000_000_000),
    "zip-bomb-100MiB-under-cap": _bomb("actions.npy", 100 * 1024**2, header=(25 * 1024**2,)),
    "lying-size-1GiB-declared-7KiB": _bomb("actions.npy", GiB, declared=12 * 25 * 3 * 2 * 4,
                                           header=(12, 25, 3, 2)),
    "lying-size-claims-more": _bomb("actions.npy", 4800, declared=12 * 25 * 3 * 2 * 8,
                                    header=(12, 25, 3, 2), descr="<f8"),
    "zip-bomb-3GB-declared-small-file": _bomb("actions.npy", 100, declared=3_000_000_000,
                                              header=(750_000_000,)),
})
CATALOGUE += [f"dataset:{k}" for k in DATASETS]
LEGAL_DATASETS: dict[str, Callable[[Path, Base], Path]] = {
    "fortran-order": _with(lambda a: a.__setitem__(OBS, np.asfortranarray(a[OBS]))),
    "big-endian": _with(lambda a: a.__setitem__("actions", a["actions"].astype(">f4"))),
    "float64-in-range": _with(lambda a: a.__setitem__(OBS, a[OBS].astype(np.float64))),
    "float16": _with(lambda a: a.__setitem__("rewards", a["rewards"].astype(np.float16))),
    "int32-assignments": _with(lambda a: a.__setitem__("assignments", a["assignments"].astype(np.int32))),
    "no-optional-arrays": _with(lambda a: (a.pop("rewards"), a.pop("assignments"))),
    "extra-entry": _entries(lambda e: e.__setitem__("README.txt", b"my data")),
    "stored-entries": _entries(lambda e: None, method=zipfile.ZIP_STORED),
    "user-metadata": _meta(lambda m: m.__setitem__("source", {"lab": "x", "runs": [1, 2]})),
    "K-gt-N": _with(lambda a: a.update(goals=np.concatenate([a["goals"], a["goals"][:, :, :1] + 1], 2))),
    # fewer goals than agents: agents share them (lga learns how often)
    "K-lt-N": _with(lambda a: a.update(goals=a["goals"][:, :, :2],
                                       assignments=np.minimum(a["assignments"], 1))),
    "v1-K-lt-N": _with(lambda a: a.update(goals=a["goals"][:, :, :2],
                                          assignments=np.minimum(a["assignments"], 1)), v1=True),
    "v1-file": lambda p, b: b.data1,
    "v1-no-optional-arrays": _with(lambda a: (a.pop("rewards"), a.pop("assignments")), v1=True),
    "no-flags": _with(lambda a: (a.pop("terminations"), a.pop("truncations"))),
    "goals-H-steps": _with(lambda a: a.__setitem__("goals", a["goals"][:, :25])),
}


@pytest.mark.parametrize("name", list(DATASETS))
def test_hostile_dataset_is_refused_by_inspect_and_train(tmp_path: Path, capsys, base: Base, name: str):
    path = DATASETS[name](tmp_path / "bad.npz", base)
    refuses(capsys, ["inspect", str(path)], [tmp_path, base.root])
    refuses(capsys, ["train", "--method", "lga", "--data", str(path), "--out", str(tmp_path / "run"), *TINY],
            [tmp_path, base.root], "--data")
    assert not (tmp_path / "run").exists() and not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("name", list(LEGAL_DATASETS))
def test_legal_dataset_variants_load_and_train(tmp_path: Path, capsys, base: Base, name: str):
    path = LEGAL_DATASETS[name](tmp_path / "ok.npz", base)
    assert main(["inspect", str(path)]) == 0, capsys.readouterr().err
    assert main(["train", "--method", "lga", "--data", str(path), "--out", str(tmp_path / "run"), *TINY]) == 0
    assert run_state(tmp_path / "run") == FINISHED


def test_hostile_dataset_through_infer(tmp_path: Path, capsys, base: Base):
    for name in ("K-lt-N", "npy-header-2.2TiB", "obs-1e300-float64", "metadata-list", "folder"):
        path = {**DATASETS, **LEGAL_DATASETS}[name](tmp_path / f"{name}.npz", base)  # K < N: not the run's K
        refuses(capsys, ["infer", str(base.run), "--data", str(path), "--out", str(tmp_path / "lam.npz")],
                [tmp_path, base.root], "--data")


def test_fewer_goals_than_agents_train_and_only_one_goal_per_agent_refuses_them(base: Base):
    a = _good_arrays(base.demos)
    shared = Demonstrations.from_arrays(a[OBS], a["actions"], a["goals"][:, :, :2])
    train(shared, preset_config("bc", iterations=1, model=ModelConfig(hidden=8)))
    with pytest.raises(InputError, match="--one-goal-per-agent needs K >= N"):
        train(shared, preset_config("lga", "one-goal", iterations=1, model=ModelConfig(hidden=8)))


# ----------------------------------------------------------------- catalogue 3: run folders


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_config(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path, Base], None]:
    def damage(run: Path, b: Base) -> None:
        info = json.loads((run / "config.json").read_text())
        out = change(info)
        (run / "config.json").write_text(json.dumps(info if out is None else out))
    return damage


def _write(name: str, data: bytes | Callable[[Path, Base], bytes]) -> Callable[[Path, Base], None]:
    def damage(run: Path, b: Base) -> None:
        (run / name).write_bytes(data(run, b) if callable(data) else data)
    return damage


def _torch_bytes(state: Any) -> bytes:
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


class Payload:
    """An object whose unpickling would run a command: weights_only must refuse it."""

    def __reduce__(self):
        return (os.system, ("touch pwned",))


def _claims_1TiB(run: Path, b: Base) -> bytes:
    """A torch zip whose pickle claims a 1 TiB storage for a 28-byte record."""
    import io
    import struct

    src = zipfile.ZipFile(io.BytesIO(_torch_bytes({"model": {"w": torch.arange(7.0)}, "in_dim": 10})))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info.filename)
            if info.filename.endswith("data.pkl"):
                data = data.replace(b"K\x07t", b"\x8a\x08" + struct.pack("<q", 2**40) + b"t", 1)
            dst.writestr(info.filename, data)
    return out.getvalue()


def _deflated_model(run: Path, b: Base) -> bytes:
    import io

    src = zipfile.ZipFile(io.BytesIO((b.run / "model.pt").read_bytes()))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info.filename))
    return out.getvalue()


def _model_state(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path, Base], bytes]:
    def make(run: Path, b: Base) -> bytes:
        state = torch.load(b.run / "model.pt", weights_only=True)
        out = change(state)
        return _torch_bytes(state if out is None else out)
    return make


RUNS: dict[str, Callable[[Path, Base], None]] = {
    "no-config": lambda r, b: (r / "config.json").unlink(),
    "config-not-json": _write("config.json", b"{train: "),
    "config-list": _write("config.json", b"[]"),
    "config-empty-object": _write("config.json", b"{}"),
    "config-binary": _write("config.json", bytes(range(256)) * 4),
    "config-100000-deep": _write("config.json", b"[" * 100_000 + b"]" * 100_000),
    "config-2MiB": _write("config.json", b'{"pad": "' + b"x" * (2 * 1024**2) + b'"}'),
    "config-NaN": _write("config.json", b'{"train": {"lr": NaN}}'),
    "config-is-folder": lambda r, b: ((r / "config.json").unlink(), (r / "config.json").mkdir()),
    "train-missing-field": _edit_config(lambda i: i["train"].pop("lr")),
    "train-unknown-field": _edit_config(lambda i: i["train"].__setitem__("warp", 9)),
    "model-missing-field": _edit_config(lambda i: i["train"]["model"].pop("hidden")),
    "train-iterations-str": _edit_config(lambda i: i["train"].__setitem__("iterations", "10")),
    "train-lr-str": _edit_config(lambda i: i["train"].__setitem__("lr", "fast")),
    "train-lr-negative": _edit_config(lambda i: i["train"].__setitem__("lr", -1)),
    "train-hidden-neg4": _edit_config(lambda i: i["train"]["model"].__setitem__("hidden", -4)),
    "train-hidden-str": _edit_config(lambda i: i["train"]["model"].__setitem__("hidden", "16")),
    "train-hidden-other": _edit_config(lambda i: i["train"]["model"].__setitem__("hidden", 32)),
    "train-method-gail": _edit_config(lambda i: i["train"].__setitem__("method", "gail")),
    "train-posterior-int": _edit_config(lambda i: i["train"].__setitem__("posterior", 3)),
    "train-model-list": _edit_config(lambda i: i["train"].__setitem__("model", [16])),
    "train-not-object": _edit_config(lambda i: i.__setitem__("train", "lga")),
    "data-n_agents-5": _edit_config(lambda i: i["data"].__setitem__("n_agents", 5)),
    "data-n_agents-str": _edit_config(lambda i: i["data"].__setitem__("n_agents", "3")),
    "data-n_agents-1": _edit_config(lambda i: i["data"].__setitem__("n_agents", 1)),
    "data-n_goals-2": _edit_config(lambda i: i["data"].__setitem__("n_goals", 2)),
    "data-no-sha256": _edit_config(lambda i: i["data"].pop("sha256")),
    "data-int": _edit_config(lambda i: i.__setitem__("data", 4)),
    "data-env-int": _edit_config(lambda i: i["data"].__setitem__("env", 4)),
    "data-env-dt-str": _edit_config(lambda i: i["data"]["env"].__setitem__("dt", "x")),
    "data-env-invalid": _edit_config(lambda i: i["data"]["env"].__setitem__("horizon", 0)),
    "no-model": lambda r, b: (r / "model.pt").unlink(),
    "no-model-no-checkpoint": lambda r, b: ((r / "model.pt").unlink(), (r / "checkpoint.pt").unlink()),
    "model-empty": _write("model.pt", b""),
    "model-truncated": _write("model.pt", lambda r, b: (b.run / "model.pt").read_bytes()[:2000]),
    "model-random": _write("model.pt", bytes(_rng(7).getrandbits(8) for _ in range(5000))),
    "model-raw-pickle": _write("model.pt", b"\x80\x04\x95cos\nsystem\n(S'touch pwned'\ntR."),
    "model-payload": _write("model.pt", lambda r, b: _torch_bytes({"model": Payload(), "in_dim": 10})),
    "model-namespace-object": _write("model.pt", lambda r, b: _torch_bytes({"model": argparse.Namespace(),
                                                                            "in_dim": 10})),
    "model-is-checkpoint": lambda r, b: shutil.copy(r / "checkpoint.pt", r / "model.pt"),
    "model-other-shape": lambda r, b: shutil.copy(b.run32 / "model.pt", r / "model.pt"),
    "model-of-bc-run": lambda r, b: shutil.copy(b.bc / "model.pt", r / "model.pt"),  # same shape: legal? no
    "model-in_dim-str": _write("model.pt", _model_state(lambda s: s.__setitem__("in_dim", "10"))),
    "model-in_dim-12": _write("model.pt", _model_state(lambda s: s.__setitem__("in_dim", 12))),
    "model-no-in_dim": _write("model.pt", _model_state(lambda s: s.pop("in_dim"))),
    "model-weights-tensor": _write("model.pt", _model_state(lambda s: s.__setitem__("model", torch.ones(3)))),
    "model-weights-missing-key": _write("model.pt", _model_state(lambda s: s["model"].pop("net.0.weight"))),
    "model-list": _write("model.pt", lambda r, b: _torch_bytes([1, 2])),
    "model-claims-1TiB": _write("model.pt", _claims_1TiB),
    "model-deflated-zip": _write("model.pt", _deflated_model),
    "model-is-folder": lambda r, b: ((r / "model.pt").unlink(), (r / "model.pt").mkdir()),
    "run-is-file": lambda r, b: (shutil.rmtree(r), r.write_text("x")),
    "run-missing": lambda r, b: shutil.rmtree(r),
    "run-foreign-folder": lambda r, b: (shutil.rmtree(r), r.mkdir(), (r / "notes.txt").write_text("x")),
}
RUNS.pop("model-of-bc-run")  # a bc model in an lga run has the same shape: not detectable, not a lie
CATALOGUE += [f"run:{k}" for k in RUNS]


@pytest.mark.parametrize("name", list(RUNS))
def test_damaged_run_is_refused_by_evaluate_render_infer(tmp_path: Path, capsys, base: Base, name: str):
    run = _copy(base.run, tmp_path / "run")
    RUNS[name](run, base)
    roots = [tmp_path, base.root]
    refuses(capsys, ["evaluate", str(run), "--episodes", "2"], roots, str(run))
    refuses(capsys, ["render", str(run), "--out", str(tmp_path / "x.gif")], roots)
    refuses(capsys, ["infer", str(run), "--data", str(base.data), "--out", str(tmp_path / "lam.npz")], roots)
    assert not (tmp_path / "pwned").exists() and not Path("pwned").exists()


def _checkpoint_state(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path, Base], None]:
    """Damage: checkpoint.pt rewritten with `change` applied to its state."""
    def make(run: Path, b: Base) -> bytes:
        state = torch.load(b.run / "checkpoint.pt", weights_only=True)
        change(state)
        return _torch_bytes(state)
    return _write("checkpoint.pt", make)


def _ck_set(key: str, value: Any) -> Callable[[Path, Base], None]:
    return _checkpoint_state(lambda s: s.__setitem__(key, value))


RESUMES: dict[str, tuple[Callable[[Path, Base], Any], list[str], str]] = {
    # (damage to an interrupted run, extra train options, what the message names)
    "checkpoint-truncated": (_write("checkpoint.pt", lambda r, b: (r / "checkpoint.pt").read_bytes()[:99]),
                             [], "checkpoint.pt"),
    "checkpoint-is-model": (lambda r, b: shutil.copy(b.run / "model.pt", r / "checkpoint.pt"), [],
                            "model.pt"),
    "checkpoint-other-shape": (lambda r, b: shutil.copy(b.run32 / "checkpoint.pt", r / "checkpoint.pt"), [],
                               "does not fit"),
    "checkpoint-iteration-str": (_ck_set("iteration", "1"), [], "iteration"),
    "checkpoint-iteration-neg": (_ck_set("iteration", -1), [], "checkpoint"),
    "checkpoint-iteration-99": (_ck_set("iteration", 99), [], "iteration 99"),
    "checkpoint-metrics-str": (_ck_set("metrics", "x"), [], "metrics"),
    "checkpoint-metrics-no-seconds": (_checkpoint_state(lambda s: [r.pop("seconds") for r in s["metrics"]]),
                                      [], "checkpoint"),
    "checkpoint-generator-int": (_ck_set("generator", 3), [], "generator"),
    "checkpoint-generator-short": (_checkpoint_state(lambda s: s.update(generator=s["generator"][:10])),
                                   [], "does not fit"),
    "checkpoint-optimizer-empty": (_ck_set("optimizer", {}), [], "does not fit"),
    "checkpoint-theta-shape": (_checkpoint_state(lambda s: s.update(
        iteration=1, metrics=s["metrics"][:1], method={"log_theta": torch.zeros(7)})), [], "does not fit"),
    "checkpoint-payload": (_write("checkpoint.pt", lambda r, b: _torch_bytes({"iteration": Payload()})), [],
                           "checkpoint.pt"),
    "resume-other-lr": (lambda r, b: None, ["--lr", "0.01"], "lr (0.001 there, 0.01 now)"),
    "resume-other-hidden": (lambda r, b: None, ["--hidden", "32"], "model.hidden"),
    "resume-other-data": (lambda r, b: None, ["--data-other"], "--data differs"),
    "resume-other-method": (lambda r, b: None, ["--method-bc"], "method"),
    "plain-on-interrupted": (lambda r, b: None, ["--no-resume"], "pass --resume"),
    "plain-on-finished": (lambda r, b: shutil.copy(b.run / "model.pt", r / "model.pt"), ["--no-resume"],
                          "--force"),
    "metrics-damaged": (_write("metrics.csv", b"iteration,seconds\n1,abc\n"), ["--inspect"], "metrics"),
}
PSEUDO = ("--data-other", "--method-bc", "--no-resume", "--inspect")  # test switches, not lga options
CATALOGUE += [f"resume:{k}" for k in RESUMES]


@pytest.mark.parametrize("name", list(RESUMES))
def test_damaged_or_mismatched_resume_is_refused(tmp_path: Path, capsys, base: Base, name: str):
    run = _copy(base.run, tmp_path / "run")
    (run / "model.pt").unlink()  # an interrupted run: a checkpoint, no model
    damage, extra, needle = RESUMES[name]
    damage(run, base)
    data = base.data
    if "--data-other" in extra:
        data = generate_demonstrations(12, seed=99).save(tmp_path / "other.npz")
    method = "bc" if "--method-bc" in extra else "lga"
    flags = [] if "--no-resume" in extra else ["--resume"]
    options = [e for e in extra if e not in PSEUDO]
    argv = (["inspect", str(run)] if "--inspect" in extra else
            ["train", "--method", method, "--data", str(data), "--out", str(run), *TINY, *options, *flags])
    refuses(capsys, argv, [tmp_path, base.root], needle)
    assert not (tmp_path / "pwned").exists()


# ----------------------------------------------------------------- catalogue 4: results folders


def _record(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path], None]:
    def damage(results: Path) -> None:
        path = next((results / "cells").glob("*.json"))
        record = json.loads(path.read_text())
        out = change(record)
        path.write_text(json.dumps(record if out is None else out))
    return damage


def _table(change: Callable[[list[dict[str, Any]]], Any]) -> Callable[[Path], None]:
    def damage(results: Path) -> None:
        records = json.loads((results / "results.json").read_text())
        out = change(records)
        (results / "results.json").write_text(json.dumps(records if out is None else out))
    return damage


RESULTS: dict[str, tuple[Callable[[Path], Any], str]] = {
    # (damage, verb that must refuse: reproduce re-reads the cell records, plot results.json)
    "cell-not-json": (lambda r: next((r / "cells").glob("*.json")).write_text("{oops"), "reproduce"),
    "cell-list": (_record(lambda c: [c]), "reproduce"),
    "cell-empty": (lambda r: next((r / "cells").glob("*.json")).write_text(""), "reproduce"),
    "cell-no-reward": (_record(lambda c: c.pop("normalised_reward")), "reproduce"),
    "cell-reward-str": (_record(lambda c: c.__setitem__("normalised_reward", "0.9")), "reproduce"),
    "cell-n_demos-str": (_record(lambda c: c.__setitem__("n_demos", "12")), "reproduce"),
    "cell-method-gail": (_record(lambda c: c.__setitem__("method", "gail")), "reproduce"),
    "cell-other-data": (_record(lambda c: c.__setitem__("data_sha256", "0" * 64)), "reproduce"),
    "cell-old-version": (_record(lambda c: c.__setitem__("record_version", 1)), "reproduce"),
    "cell-deep": (lambda r: next((r / "cells").glob("*.json")).write_text("[" * 50000 + "]" * 50000),
                  "reproduce"),
    "dataset-corrupt": (lambda r: (r / "data" / "seed0.npz").write_bytes(b"PK\x03\x04garbage"), "reproduce"),
    "dataset-other-data": (lambda r: generate_demonstrations(12, seed=5).save(r / "data" / "seed0.npz"),
                           "reproduce"),
    "dataset-fewer-other": (lambda r: generate_demonstrations(5, seed=5).save(r / "data" / "seed0.npz"),
                            "reproduce"),
    "results-is-file": (lambda r: (shutil.rmtree(r), r.write_text("x")), "reproduce"),
    "table-missing": (lambda r: (r / "results.json").unlink(), "plot"),
    "table-not-json": (lambda r: (r / "results.json").write_text("[{"), "plot"),
    "table-object": (_table(lambda t: {"records": t}), "plot"),
    "table-empty": (_table(lambda t: []), "plot"),
    "table-record-str": (_table(lambda t: ["cell"]), "plot"),
    "table-no-seed": (_table(lambda t: [t[0].pop("seed"), t][1]), "plot"),
    "table-reward-str": (_table(lambda t: t[0].__setitem__("normalised_reward", "high")), "plot"),
    "table-seed-float": (_table(lambda t: t[0].__setitem__("seed", 0.5)), "plot"),
    "table-Infinity": (lambda r: (r / "results.json").write_text('[{"seed": Infinity}]'), "plot"),
    "figures-is-file": (lambda r: (r / "figures").write_text("x"), "plot"),
}
CATALOGUE += [f"results:{k}" for k in RESULTS]


@pytest.mark.parametrize("name", list(RESULTS))
def test_damaged_results_folder_is_refused(tmp_path: Path, capsys, base: Base, name: str):
    results = _copy(base.results, tmp_path / "R")
    damage, verb = RESULTS[name]
    damage(results)
    argv = ["reproduce", "--out", str(results), *GRID] if verb == "reproduce" else ["plot", str(results)]
    named = f"{results}/cells/" if name.startswith("cell-") else None  # the record at fault
    refuses(capsys, argv, [tmp_path, base.root], named)


# ----------------------------------------------------------------- catalogue 5: paths and the OS

LONG = "r" * 251  # a legal name: with the temporary file's suffix added it would pass 255 bytes


def _file(t: Path, name: str = "f") -> Path:
    (t / name).write_text("x")
    return t / name


def _folder(t: Path, name: str = "f") -> Path:
    (t / name).mkdir()
    return t / name


def _fifo(t: Path) -> Path:
    os.mkfifo(t / "p")
    return t / "p"


def _train_out(b: Base, out: Path | str, *extra: str) -> list[str]:
    return ["train", "--method", "bc", "--data", str(b.data), "--out", str(out), *extra]


def _infer_out(b: Base, out: Path, *extra: str) -> list[str]:
    return ["infer", str(b.run), "--data", str(b.data), "--out", str(out), *extra]


GEN2 = ["generate", "--episodes", "2", "--quiet"]
PATHS: dict[str, Callable[[Path, Base], list[str]]] = {
    "generate-out-folder-force": lambda t, b: [*GEN2, "--out", str(_folder(t)), "--force"],
    "generate-out-under-file": lambda t, b: [*GEN2, "--out", str(_file(t) / "d.npz")],
    "generate-out-deep-under-file": lambda t, b: [*GEN2, "--out", str(_file(t) / "a" / "b" / "d.npz")],
    "generate-out-256-bytes": lambda t, b: [*GEN2, "--out", str(t / ("x" * 256))],
    "generate-out-folder-256-bytes": lambda t, b: [*GEN2, "--out", str(t / ("x" * 256) / "d.npz")],
    "generate-out-exists": lambda t, b: [*GEN2, "--out", str(_file(t, "d.npz"))],
    "generate-out-fifo": lambda t, b: [*GEN2, "--out", str(_fifo(t)), "--force"],
    "generate-out-proc": lambda t, b: [*GEN2, "--out", "/proc/lga-no/d.npz"],
    "generate-out-proc-file": lambda t, b: [*GEN2, "--out", "/proc/version", "--force"],
    "generate-out-sys": lambda t, b: [*GEN2, "--out", "/sys/lga-no.npz"],
    "train-out-file": lambda t, b: _train_out(b, _file(t)),
    "train-out-under-file": lambda t, b: _train_out(b, _file(t) / "run"),
    "train-out-256-bytes": lambda t, b: _train_out(b, t / ("x" * 256)),
    "train-out-proc": lambda t, b: _train_out(b, "/proc/lga-run", *TINY),
    "train-data-empty-path": lambda t, b: ["train", "--method", "bc", "--data", "", "--out", str(t / "run")],
    "train-out-foreign": lambda t, b: _train_out(b, _file(_folder(t, "mine"), "thesis.tex").parent),
    "render-out-exists": lambda t, b: ["render", str(b.run), "--out", str(_file(t, "g.gif"))],
    "render-out-folder": lambda t, b: ["render", str(b.run), "--out", str(_folder(t)), "--force"],
    "render-out-under-file": lambda t, b: ["render", str(b.run), "--out", str(_file(t) / "g.gif")],
    "infer-out-exists": lambda t, b: _infer_out(b, _file(t, "l.npz")),
    "infer-out-folder": lambda t, b: _infer_out(b, _folder(t), "--force"),
    "infer-out-256-bytes": lambda t, b: _infer_out(b, t / ("l" * 256)),
    "reproduce-out-file": lambda t, b: ["reproduce", "--out", str(_file(t)), *GRID],
    "reproduce-out-under-file": lambda t, b: ["reproduce", "--out", str(_file(t) / "R"), *GRID],
    "reproduce-no-cells": lambda t, b: ["reproduce", "--out", str(t / "R"), "--methods", "bc",
                                        "--presets", "paper"],
    "plot-missing": lambda t, b: ["plot", str(t / "nothing")],
    "inspect-foreign-folder": lambda t, b: ["inspect", str(_folder(t))],
    "evaluate-assignment-bad": lambda t, b: ["evaluate", str(b.run), "--assignment", "0,0,x"],
    "evaluate-assignment-short": lambda t, b: ["evaluate", str(b.run), "--assignment", "0,1"],
    "evaluate-assignment-range": lambda t, b: ["evaluate", str(b.run), "--assignment", "0,1,7"],
    "render-assignment-range": lambda t, b: ["render", str(b.run), "--out", str(t / "g.gif"),
                                             "--assignment", "1,3,0"],
    "evaluate-builtin-env-missing": lambda t, b: ["evaluate", str(_mine(t))],
    "infer-other-agents": lambda t, b: ["infer", str(b.run), "--data", str(_n2(t)), "--out", str(t / "l")],
    "train-resume-other-agents": lambda t, b: ["train", "--method", "lga", "--data", str(_n2(t)), "--out",
                                               str(_copy(b.run, t / "run")), "--resume", *TINY],
}
CATALOGUE += [f"path:{k}" for k in PATHS]
SCHEDULE = ["0:0,1,2;x:1,2,0", "garbage", "", "0:0,1,2;99999:1,2,0", "5:0,1,2", "0:0,0,-1", "0:0,1",
            "0:0,1,2;3:0,1,2;2:1,2,0", "0:0,1,9"]
for i, text in enumerate(SCHEDULE):
    PATHS[f"evaluate-schedule-{i}"] = lambda t, b, text=text: ["evaluate", str(b.run), "--schedule", text]
PATHS["render-schedule-range"] = lambda t, b: ["render", str(b.run), "--out", str(t / "g.gif"), "--schedule",
                                               "0:0,1,2;4:1,3,0"]
PATHS["schedule-and-assignment"] = lambda t, b: ["evaluate", str(b.run), "--schedule", "0:0,1,2",
                                                 "--assignment", "0,1,2"]
for name, extra in (("scenario-fly", ["--scenario", "fly"]),
                    ("swap-rate-2", ["--scenario", "swap", "--swap-rate", "2"]),
                    ("speed-crosses-arena", ["--scenario", "moving", "--speed-max", "100"]),
                    ("speed-min-gt-max", ["--scenario", "moving", "--speed-min", ".5", "--speed-max", ".2"]),
                    ("relay-goals-not-multiple", ["--scenario", "relay", "--goals", "4"]),
                    ("relay-radius-0", ["--scenario", "relay", "--relay-radius", "0", "--goals", "6"])):
    PATHS[f"generate-{name}"] = lambda t, b, extra=extra: [*GEN2, "--out", str(t / "x.npz"), *extra]
for name, extra in (("max-below-iterations", ["--max-iterations", "1", "--iterations", "5"]),
                    ("settle-tol-1", ["--settle-tol", "1"]), ("switch-rate-1", ["--switch-rate", "1"]),
                    ("posterior-fly", ["--posterior", "fly"])):
    PATHS[f"train-{name}"] = lambda t, b, extra=extra: _train_out(b, t / "run", *TINY, *extra)
PATHS["infer-posterior-x"] = lambda t, b: _infer_out(b, t / "l.npz", "--posterior", "x")
PATHS["reproduce-suite-fly"] = lambda t, b: ["reproduce", "--out", str(t / "R"), "--suite", "fly"]
CATALOGUE += [f"path:{k}" for k in PATHS if f"path:{k}" not in CATALOGUE]


def _n2(t: Path) -> Path:
    from lga.config import EnvConfig

    return generate_demonstrations(4, seed=0, env_config=EnvConfig(n_agents=2, n_goals=3)).save(t / "n2.npz")


def _mine(t: Path) -> Path:
    """A finished run on data from elsewhere (no env in its metadata)."""
    gen = generate_demonstrations(8, seed=2)
    data = Demonstrations.from_arrays(gen.observations, gen.actions, gen.goals,
                                      positions=gen.positions).save(t / "mine.npz")
    assert main(["train", "--method", "bc", "--data", str(data), "--out", str(t / "mine-run"), *TINY]) == 0
    return t / "mine-run"


@pytest.mark.parametrize("name", list(PATHS))
def test_path_the_os_or_lga_refuses(tmp_path: Path, capsys, base: Base, name: str):
    argv = PATHS[name](tmp_path, base)
    capsys.readouterr()
    refuses(capsys, argv, [tmp_path, base.root])


def test_a_long_legal_name_works(tmp_path: Path, base: Base, capsys):
    out = tmp_path / f"{LONG}.npz"[-255:]
    assert len(out.name) == 255
    assert main(["generate", "--episodes", "3", "--out", str(out), "--quiet"]) == 0
    assert Demonstrations.load(out).n_episodes == 3
    run = tmp_path / LONG
    assert main(["train", "--method", "bc", "--data", str(out), "--out", str(run), *TINY]) == 0
    assert not temp_files(tmp_path)


def test_the_sweep_removes_only_our_files_of_writers_that_are_gone(tmp_path: Path):
    from lga.io import sweep_temp

    zombie = os.fork()
    if zombie == 0:
        os._exit(0)
    _wait_for(lambda: _gone(zombie))  # ended, not yet reaped: a zombie
    reaped = os.fork()
    if reaped == 0:
        os._exit(0)
    os.waitpid(reaped, 0)
    names = {"live": f".d.npz.lga-{os.getpid()}-0123abcd.tmp", "zombie": f".d.npz.lga-{zombie}-0123abcd.tmp",
             "reaped": f".d.npz.lga-{reaped}-0123abcd.tmp", "other-file": f".e.npz.lga-{reaped}-0123abcd.tmp",
             "not-ours": ".d.npz.12345678.tmp", "users": "d.npz.lga-1-0123abcd.tmp"}
    for name in names.values():
        (tmp_path / name).write_text("x")
    removed = {p.name for p in sweep_temp(tmp_path, "d.npz")}
    assert removed == {names["zombie"], names["reaped"]}
    assert {p.name for p in sweep_temp(tmp_path)} == {names["other-file"]}
    assert {p.name for p in tmp_path.iterdir()} == {names["live"], names["not-ours"], names["users"]}
    os.waitpid(zombie, 0)


def test_each_catalogued_bad_input_has_its_own_id():
    twice = sorted({c for c in CATALOGUE if CATALOGUE.count(c) > 1})
    assert not twice, twice


# --------------------------------------------------------------------------------- the boundary


def test_debug_shows_the_traceback_and_json_has_no_nan(tmp_path: Path, capsys, monkeypatch):
    assert main(["--debug", "inspect", str(tmp_path / "none.npz")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("lga inspect: error:")
    monkeypatch.setenv("LGA_DEBUG", "1")
    assert main(["inspect", str(tmp_path / "none.npz")]) == 2
    assert "Traceback" in capsys.readouterr().err
    assert json.loads(json.dumps(json_safe({"a": [math.nan, 1.0, {"b": math.inf}]}), allow_nan=False)) == \
        {"a": [None, 1.0, {"b": None}]}


def test_an_unexpected_error_is_one_line_exit_1(tmp_path: Path, capsys, monkeypatch):
    import lga.data.dataset

    monkeypatch.setattr(lga.data.dataset.Demonstrations, "summary", lambda self: 1 / 0)
    path = generate_demonstrations(2, seed=0).save(tmp_path / "d.npz")
    assert main(["inspect", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ZeroDivisionError" in err and "--debug" in err


def test_evaluate_json_prints_null_for_nan(base: Base, capsys, monkeypatch):
    import lga.evaluation

    real = lga.evaluation.evaluate

    def degenerate(*args, **kwargs):
        out = real(*args, **kwargs)
        out["normalised_reward"] = math.nan  # what expert == random would give
        return out

    monkeypatch.setattr(lga.evaluation, "evaluate", degenerate)
    assert main(["evaluate", str(base.run), "--episodes", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["normalised_reward"] is None


# ------------------------------------------------------------------------------------ bombs

BOMBS = ["zip-bomb-3GB-npy", "zip-bomb-3GB-metadata", "npy-header-2.2TiB", "npy-header-1GiB",
         "lying-size-1GiB-declared-7KiB", "zip-bomb-100MiB-under-cap", "sparse-3GiB"]


@pytest.mark.parametrize("name", BOMBS)
def test_bombs_are_refused_in_under_a_second_and_100_MB(tmp_path: Path, base: Base, name: str, capsys):
    path = DATASETS[name](tmp_path / "bomb.npz", base)
    assert path.stat().st_size < 4 * 1024**2 or name == "sparse-3GiB"
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(InputError) as e:
        Demonstrations.load(path)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rss = _load_peak_rss(path)
    print(f"{name}: {path.stat().st_size} bytes on disk, refused in {seconds * 1000:.1f} ms, "
          f"peak traced {peak / 1e6:.2f} MB, fresh process's peak RSS +{rss / 1e6:.1f} MB: {e.value}")
    assert seconds < 1.0 and peak < 100e6 and rss < 100e6


def _load_peak_rss(path: Path) -> int:
    """How far Demonstrations.load(path) raises a fresh process's peak resident memory (VmHWM,
    which covers what numpy's and zlib's C allocations take, beyond tracemalloc's view)."""
    code = ("import sys\n"
            "from lga.data.dataset import Demonstrations\n"
            "from lga.errors import InputError\n"
            "def hwm():\n"
            "    line = next(x for x in open('/proc/self/status') if x.startswith('VmHWM'))\n"
            "    return int(line.split()[1]) * 1024\n"
            "before = hwm()\n"
            "try:\n"
            "    Demonstrations.load(sys.argv[1])\n"
            "except InputError:\n"
            "    pass\n"
            "print(hwm() - before)\n")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    return int(out.stdout)


def test_a_checkpoint_bomb_is_refused_before_torch_reads_it(tmp_path: Path, base: Base):
    stream, crc = deflate_zeros(b"", 3_000_000_000)
    path = tmp_path / "model.pt"
    path.write_bytes(raw_zip([("archive/data.pkl", stream, 8, 3_000_000_000, crc)]))
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="compressed entries"):
        load_model_state(path)
    assert time.perf_counter() - t0 < 1.0 and tracemalloc.get_traced_memory()[1] < 100e6
    tracemalloc.stop()


# --------------------------------------------------------------------- kill -9 and resumes

GEN = ["generate", "--episodes", "600", "--seed", "7", "--quiet"]
TRAIN = ["train", "--method", "lga", "--iterations", "6", "--max-iterations", "6", "--steps-per-iteration",
         "10", "--hidden", "16", "--batch-size", "128", "--restarts", "1", "--quiet"]
REPRO = ["reproduce", "--methods", "bc,lga", "--demos", "12", "--seeds", "0", "--iterations", "2",
         "--steps-per-iteration", "10", "--hidden", "16", "--batch-size", "128", "--eval-episodes", "3",
         "--restarts", "1", "--no-plot", "--quiet"]
VOLATILE = {"train_seconds", "git_commit"}


def _argv(kind: str, out: Path, data: Path) -> list[str]:
    if kind == "generate":
        return [*GEN, "--out", str(out), "--force"]
    if kind == "train":
        return [*TRAIN, "--data", str(data), "--out", str(out), "--resume"]
    return [*REPRO, "--out", str(out)]


def _no_half_written_files(root: Path) -> None:
    """Every file under a final name is whole: it loads as what its name says."""
    for p in root.rglob("*"):
        if not p.is_file() or p in temp_files(root) or p.name == ".lock" or p.suffix in (".out", ".err"):
            continue
        if p.suffix == ".npz":
            Demonstrations.load(p)
        elif p.name == "checkpoint.pt":
            load_checkpoint(p)
        elif p.name == "model.pt":
            load_model_state(p)
        elif p.name == "config.json":
            read_run_info(p.parent)
        elif p.name == "metrics.csv":
            read_metrics(p.parent)
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".csv":
            list(csv.reader(p.open()))


def _tensors_equal(a: Any, b: Any) -> bool:
    """Equal bit for bit: tensors by dtype and value, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_tensors_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_tensors_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _without_seconds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _same_run(a: Path, b: Path) -> None:
    """Bit-identical runs: weights, Adam moments, RNG, method state, metrics (wall time aside)."""
    assert (a / "config.json").read_bytes() == (b / "config.json").read_bytes()
    ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    ca["metrics"], cb["metrics"] = _without_seconds(ca["metrics"]), _without_seconds(cb["metrics"])
    assert _tensors_equal(ca, cb)
    assert _tensors_equal(load_model_state(a / "model.pt"), load_model_state(b / "model.pt"))
    assert _tensors_equal(_without_seconds(read_metrics(a)), _without_seconds(read_metrics(b)))


def _same_grid(a: Path, b: Path) -> None:
    recs = [sorted(({k: v for k, v in json.loads(p.read_text()).items() if k not in VOLATILE}
                    for p in (r / "cells").glob("*.json")), key=lambda r: r["cell"]) for r in (a, b)]
    assert recs[0] == recs[1] and len(recs[0]) == 2
    assert (a / "data" / "seed0.npz").read_bytes() == (b / "data" / "seed0.npz").read_bytes()
    for run in (a / "runs").iterdir():
        _same_run(run, b / "runs" / run.name)


@pytest.fixture(scope="module")
def references(base: Base, tmp_path_factory) -> dict[str, Any]:
    """Uninterrupted runs of each command, and how long each took in a warm child."""
    root = tmp_path_factory.mktemp("ref")
    refs: dict[str, Any] = {}
    assert lga_child.run(["inspect", str(base.data)], root, "warm")[0] == 0  # the server's start-up
    for kind in ("generate", "train", "reproduce"):
        out = root / kind
        t0 = time.perf_counter()
        code, _, err = lga_child.run(_argv(kind, out, base.data), root, kind)
        refs[kind] = (out, time.perf_counter() - t0)
        assert code == 0, err
    return refs


def _kill_trials() -> list[Any]:
    """Seeded random kill points: by time (a fraction of the uninterrupted run's duration) and
    at exact file-write events (the n-th atomic write: part-way, before or after its rename)."""
    rng = random.Random(20240808)
    writes = {"generate": 1, "train": 14, "reproduce": 20}  # atomic writes of one uninterrupted run
    trials = []
    for kind, n_time, n_event in (("generate", 3, 4), ("train", 5, 6), ("reproduce", 3, 4)):
        for _ in range(n_time):
            at = round(rng.uniform(0.05, 0.95), 3)
            trials.append(pytest.param(kind, ("time", at), id=f"{kind}-at-{at:.0%}-of-its-run"))
        for _ in range(n_event):
            phase = rng.choice(["partial", "before", "after"])
            n = rng.randint(1, writes[kind])
            nbytes = rng.randint(1, 40_000)
            trials.append(pytest.param(kind, (phase, n, nbytes), id=f"{kind}-write{n}-{phase}"))
    trials.append(pytest.param("reproduce-2-workers", ("time", 0.6), id="reproduce-2-workers-at-60%"))
    # The window that once hid a bug: the last checkpoint renamed, its metrics.csv not yet.
    trials.append(pytest.param("train", ("before", 13, 0), id="train-before-its-last-metrics"))
    trials.append(pytest.param("reproduce", ("before", 7, 0), id="reproduce-before-a-cells-last-metrics"))
    return trials


KILL_TRIALS = _kill_trials()


@pytest.mark.slow
@pytest.mark.parametrize("kind, when", KILL_TRIALS)
def test_kill_9_then_resume_is_bit_identical(tmp_path: Path, base: Base, references, kind: str, when):
    workers = ["--workers", "2"] if kind == "reproduce-2-workers" else []
    kind = kind.split("-2")[0]
    ref, duration = references[kind]
    out = tmp_path / kind
    argv = [*_argv(kind, out, base.data), *workers]
    if when[0] == "time":
        proc = lga_child.start(argv, tmp_path, "killed")
        time.sleep(when[1] * duration)
        alive = proc.is_alive()
        if alive:
            os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        print(f"{kind}: kill -9 at {when[1] * duration:.2f} s of a {duration:.2f} s run: "
              + ("landed mid-run" if alive and proc.exitcode == -signal.SIGKILL else "it had ended"))
    else:
        proc = lga_child.start(argv, tmp_path, "killed", kill_at=when)
        proc.join()
        assert proc.exitcode == -signal.SIGKILL, "the kill point was never reached"
    time.sleep(0.05)  # let the kernel reap the pool workers of a killed reproduce
    _no_half_written_files(tmp_path)
    if kind == "train":
        assert run_state(out) in (EMPTY, INTERRUPTED, FINISHED)
    code, _, err = lga_child.run(argv, tmp_path, "resumed")
    assert code == 0, err
    assert temp_files(tmp_path) == []
    if kind == "generate":
        assert out.read_bytes() == ref.read_bytes()
    elif kind == "train":
        _same_run(out, ref)
    else:
        _same_grid(out, ref)


def test_force_killed_before_its_first_checkpoint_leaves_no_old_model(tmp_path: Path, base: Base, capsys):
    """Issue 8, items 1 and 3: the old run's files go before the new config is written; a run
    stopped there is empty (not a model under the wrong config) and starts again either way."""
    for phase in ("before", "after"):  # the new config.json's write: killed before / after its rename
        run = _copy(base.run, tmp_path / f"run-{phase}")
        argv = ["train", "--method", "lga", "--data", str(base.data), "--out", str(run), *TINY, "--seed", "5"]
        proc = lga_child.start([*argv, "--force"], tmp_path, phase, kill_at=(phase, 1, 0))
        proc.join()
        assert proc.exitcode == -signal.SIGKILL
        assert run_state(run) == EMPTY and not (run / "model.pt").exists()
        refuses(capsys, ["evaluate", str(run)], [tmp_path, base.root], "RUN")
        again = [*argv, "--resume"] if phase == "before" else argv  # either way: it starts afresh
        code, _, err = lga_child.run(again, tmp_path, f"{phase}-again")
        assert code == 0 and ("nothing to resume" in err) == (phase == "before"), err
        assert read_run_info(run)["train"]["seed"] == 5
        assert not temp_files(tmp_path)


# ------------------------------------------------------------------------ locks and processes


def _wait_for(condition: Callable[[], bool], seconds: float = 60) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_two_trains_on_one_folder(tmp_path: Path, base: Base, capsys):
    run = tmp_path / "R"
    a = lga_child.start([*TRAIN, "--data", str(base.data), "--out", str(run)], tmp_path, "a",
                        pause_at=(3, 3.0))  # holding the lock, in the write of its first metrics
    _wait_for(lambda: owner(run)[0] == a.pid)
    code, _, err = lga_child.run([*TINY_TRAIN(base, run), "--seed", "1"], tmp_path, "b")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{run} is in use by PID {a.pid} (lga train)" in err
    gif = str(tmp_path / "g.gif")
    for argv in (["evaluate", str(run)], [*TINY_TRAIN(base, run), "--force"],
                 [*TINY_TRAIN(base, run), "--resume"], ["render", str(run), "--out", gif]):
        assert main(argv) == 2
        assert f"in use by PID {a.pid}" in capsys.readouterr().err
    assert main(["inspect", str(run)]) == 0
    assert f"running (PID {a.pid}" in capsys.readouterr().out
    a.join()
    assert a.exitcode == 0
    assert read_run_info(run)["train"]["iterations"] == 6 and len(read_metrics(run)) == 6 + 1  # + final fit
    assert run_state(run) == FINISHED and owner(run) == (None, "")


def TINY_TRAIN(base: Base, run: Path) -> list[str]:
    return ["train", "--method", "lga", "--data", str(base.data), "--out", str(run), *TINY]


def test_two_trains_started_together(tmp_path: Path, base: Base):
    run = tmp_path / "R"
    procs = [lga_child.start([*TRAIN, "--data", str(base.data), "--out", str(run), "--seed", str(s),
                              "--iterations", str(6 + s), "--max-iterations", str(6 + s)],
                              tmp_path, f"p{s}", pause_at=(1, 1.0))
             for s in (0, 1)]
    for p in procs:
        p.join()
    codes = sorted(p.exitcode for p in procs)
    assert codes == [0, 2], codes
    winner, loser = sorted(procs, key=lambda p: p.exitcode)
    err = loser.err.read_text().strip()
    assert len(err.splitlines()) == 1 and f"is in use by PID {winner.pid}" in err, err
    seed = read_run_info(run)["train"]["seed"]
    assert len(read_metrics(run)) == 6 + seed + 1 and procs[seed] is winner  # the winner's, + final fit


def test_two_reproduce_share_the_grid_each_cell_trained_once(tmp_path: Path):
    results, log = tmp_path / "R", tmp_path / "trained.log"
    grid = ["reproduce", "--out", str(results), "--methods", "bc,lga", "--demos", "12", "--seeds", "0,1",
            *TINY, "--eval-episodes", "3", "--no-plot"]
    procs = [lga_child.start(grid, tmp_path, f"g{i}", count_log=log) for i in range(2)]
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0], [p.err.read_text() for p in procs]
    lines = log.read_text().splitlines()
    cells = [line.split()[1] for line in lines]
    assert sorted(cells) == sorted(set(cells)) and len(cells) == 4, lines
    by_process = {p.pid: sum(line.startswith(f"{p.pid} ") for line in lines) for p in procs}
    print(f"cells trained per process: {by_process}")
    assert len(json.loads((results / "results.json").read_text())) == 4


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _end(pids: list[int]) -> None:
    """SIGKILL those of `pids` (processes this test started) still running."""
    for pid in pids:
        if not _gone(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _cell_owners(results: Path) -> set[int | None]:
    return {owner(r)[0] for r in (results / "runs").glob("*")}


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state in ("Z", "X")  # a zombie has ended; only its exit status waits to be read


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_die_with_a_killed_parent(tmp_path: Path):
    results = tmp_path / "R"
    grid = ["reproduce", "--out", str(results), "--methods", "bc,lga", "--demos", "12", "--seeds", "0,1",
            *TINY, "--eval-episodes", "3", "--no-plot", "--workers", "2"]
    parent = lga_child.start(grid, tmp_path, "parent", pause_at=(4, 60.0))  # each worker: its 2nd write

    _wait_for(lambda: len(_cell_owners(results) & set(_children(parent.pid))) == 2)  # both hold a cell
    workers = _children(parent.pid)
    os.kill(parent.pid, signal.SIGKILL)
    t0 = time.monotonic()
    try:
        _wait_for(lambda: all(_gone(w) for w in workers), seconds=5)
        print(f"{len(workers)} workers gone {time.monotonic() - t0:.3f} s after kill -9 of their parent")
    finally:
        _end(workers)  # survivors of a failure, so they do not outlive the test
    parent.join()


def test_progress_bars_leave_no_thread_for_a_fork_to_catch():
    """The grid forks its workers from a process that has drawn bars (the datasets', the cells');
    a thread alive there (tqdm's monitor takes tqdm's lock every few seconds) can be caught
    holding a lock at the fork, and the worker's first bar then waits forever. A fresh
    interpreter, so no other test's threads count."""
    code = ("import threading, torch\n"
            "from lga.config import ModelConfig, preset_config\n"
            "from lga.data.generate import generate_demonstrations\n"
            "from lga.trainer import train\n"
            "torch.set_num_threads(1)\n"
            "demos = generate_demonstrations(2, seed=0, progress=True)\n"
            "train(demos, preset_config('lga', iterations=1, steps_per_iteration=2,\n"
            "                           model=ModelConfig(hidden=8)), progress=True)\n"
            "print(sorted(t.name for t in threading.enumerate()))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['MainThread']"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_watchdog_ends_a_worker_without_prctl(tmp_path: Path):
    pid_file = tmp_path / "grandchild"
    middle = lga_child.start_watchdog_pair(pid_file)
    _wait_for(lambda: pid_file.exists() and pid_file.read_text() != "")
    grandchild = int(pid_file.read_text())
    os.kill(middle.pid, signal.SIGKILL)
    t0 = time.monotonic()
    try:
        _wait_for(lambda: _gone(grandchild), seconds=5)
        print(f"watchdog: gone {time.monotonic() - t0:.3f} s after its parent")
    finally:
        _end([grandchild])
    middle.join()


def test_ctrl_c_exits_130_with_the_resume_hint_and_resumes_exactly(tmp_path: Path, base: Base, references):
    run = tmp_path / "run"
    argv = [*TRAIN, "--data", str(base.data), "--out", str(run)]
    proc = lga_child.start(argv, tmp_path, "int", pause_at=(6, 60.0))  # in its 3rd checkpoint's write
    metrics = run / "metrics.csv"
    _wait_for(lambda: metrics.exists() and len(metrics.read_text().splitlines()) == 3  # 2 rows: paused
              and len(list(run.glob(".checkpoint.pt.lga-*.tmp"))) == 1)
    os.kill(proc.pid, signal.SIGINT)
    proc.join()
    err = proc.err.read_text()
    assert proc.exitcode == 130 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "lga train: interrupted" in err and "--resume" in err
    assert not temp_files(tmp_path) and len(read_metrics(run)) == 2  # the write it was in was dropped
    code, _, err = lga_child.run([*argv, "--resume"], tmp_path, "int-resume")
    assert code == 0, err
    _same_run(run, references["train"][0])


def test_ctrl_c_inside_torchs_writer_is_an_interrupt_and_drops_the_write(tmp_path: Path, monkeypatch):
    # A SIGINT that lands while torch.save's C++ zip writer is calling the file's write: raised
    # there, the KeyboardInterrupt would come out of torch.save as a RuntimeError.
    from lga.checkpoints import save_checkpoint

    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"x": torch.zeros(3)})
    before = path.read_bytes()
    real_save = torch.save

    def save(obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        class Interrupted:  # the file as torch's writer sees it; its second write gets a Ctrl-C
            calls = 0

            def write(self, data: Any) -> int:
                Interrupted.calls += 1
                if Interrupted.calls == 2:
                    os.kill(os.getpid(), signal.SIGINT)
                return f.write(data)

            def flush(self) -> None:
                f.flush()

        real_save(obj, Interrupted(), *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    # Python's own Ctrl-C handler, whatever this process inherited (a background job ignores SIGINT)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            save_checkpoint(path, {"x": torch.ones(1000)})
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert path.read_bytes() == before and not temp_files(tmp_path)


def _grid_with_two_busy_workers(tmp_path: Path) -> tuple[Path, list[str], Any, list[int]]:
    """A two-worker reproduce paused in its writes, once both workers hold a cell: (results
    folder, argv, parent, worker PIDs)."""
    results = tmp_path / "R"
    grid = ["reproduce", "--out", str(results), "--methods", "bc,lga", "--demos", "12", "--seeds", "0",
            *TINY, "--eval-episodes", "3", "--no-plot", "--workers", "2"]
    parent = lga_child.start(grid, tmp_path, "parent", pause_at=(4, 60.0))
    _wait_for(lambda: len(_cell_owners(results) & set(_children(parent.pid))) == 2)
    return results, grid, parent, _children(parent.pid)


def test_ctrl_c_of_reproduce_ends_its_workers(tmp_path: Path):
    _, _, parent, workers = _grid_with_two_busy_workers(tmp_path)
    os.kill(parent.pid, signal.SIGINT)
    parent.join(30)
    err = parent.err.read_text()
    assert parent.exitcode == 130 and len(err.strip().splitlines()) == 1, err
    assert "run the same command again" in err
    _wait_for(lambda: all(_gone(w) for w in workers), seconds=5)


def test_a_killed_worker_is_one_line_and_the_grid_resumes(tmp_path: Path):
    results, grid, parent, workers = _grid_with_two_busy_workers(tmp_path)
    os.kill(workers[0], signal.SIGKILL)  # as the OOM killer would
    parent.join(30)
    err = parent.err.read_text()
    assert parent.exitcode == 2 and len(err.strip().splitlines()) == 1, err
    assert "a worker process died" in err and "run the same command again" in err
    _wait_for(lambda: all(_gone(w) for w in workers), seconds=5)
    code, _, err = lga_child.run(grid, tmp_path, "again")
    assert code == 0 and len(json.loads((results / "results.json").read_text())) == 2, err


def test_a_closed_stdout_is_quiet(tmp_path: Path, base: Base):
    """`lga inspect f | head -1`, in the real interpreter: no BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "lga.cli", "inspect", str(base.data)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    proc.stdout.close()  # the reader is gone before lga writes
    err = proc.stderr.read().decode()
    assert proc.wait(60) == 141 and err == "", err


def test_a_full_disk_is_one_line_and_keeps_the_old_file(tmp_path: Path, base: Base):
    (tmp_path / "data").mkdir()
    out = tmp_path / "data" / "d.npz"
    shutil.copy(base.data, out)
    before = snapshot(tmp_path / "data")
    code, _, err = lga_child.run(["generate", "--episodes", "300", "--out", str(out), "--force", "--quiet"],
                                 tmp_path / "logs", fsize=200_000)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "File too large" in err, err
    assert snapshot(tmp_path / "data") == before
    run = tmp_path / "run"
    code, _, err = lga_child.run([*TRAIN, "--data", str(base.data), "--out", str(run)], tmp_path / "logs",
                                 "train", fsize=10_000)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--resume" in err, err
    _no_half_written_files(run)
    code, _, err = lga_child.run([*TRAIN, "--data", str(base.data), "--out", str(run), "--resume"],
                                 tmp_path / "logs", "resume")
    assert code == 0 and not temp_files(tmp_path), err
