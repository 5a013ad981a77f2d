"""The paper's experiment (Section 4, Appendix C) as a resumable grid of cells.

A cell is one (method, preset, number of demonstrations, seed). Each seed has one dataset,
RESULTS_DIR/data/seed<s>.npz, shared by every method and count: a count takes its first
episodes, and generation is prefix-stable, so any two grids of the same seed train on the same
data for the same count. Every cell trains in its own run folder RESULTS_DIR/runs/<cell>/
(lga.runs: resumable mid-cell, opened by every CLI verb) and, once evaluated, writes one record
atomically to RESULTS_DIR/cells/<cell>.json naming its dataset's SHA-256 and its full config;
the tables results.csv / results.json are rebuilt from those records. A finished cell is
skipped only if its record was made on the very data the grid would give it now.

A cell is claimed by holding its run folder's lock (lga.lock) while it trains and is
evaluated, so two `lga reproduce` processes on one folder share the cells instead of training
each twice: a process skips the cells another holds, and at the end waits for them (and
finishes any whose owner died). Pool workers die with the process that started them.
"""

from __future__ import annotations

import csv
import ctypes
import hashlib
import io
import json
import math
import multiprocessing
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from lga import __version__
from lga.config import (
    LGA_ONLY_PRESETS,
    METHODS,
    PRESETS,
    EnvConfig,
    MethodName,
    PresetName,
    Scenario,
    TrainConfig,
    opt,
    preset_config,
    scenario_config,
)
from lga.data.dataset import Demonstrations, checksum
from lga.data.generate import generate_demonstrations
from lga.errors import InputError
from lga.evaluate import evaluate, label_monitor
from lga.io import atomic_write, check_target, sweep_temp
from lga.lock import InUse, hold
from lga.runs import CHECKPOINT, is_finished, load_run, read_metrics, run_env
from lga.schema import NAN_OK, parse_json, require, validate
from lga.train import train

PAPER_DEMOS = (500, 1500, 2500, 3500)
DATA_SEED_OFFSET = 1000  # dataset of seed s is generated with seed 1000 + s
EVAL_SEED = 2024  # every cell is evaluated on the same 100 episodes
RECORD_VERSION = 2  # records before this did not name their dataset
Backend = Literal["local", "ray"]


@dataclass(frozen=True)
class Cell:
    method: MethodName
    preset: PresetName
    n_demos: int
    seed: int
    variant: str = ""  # a hash of every grid setting that is not the default (GridConfig.variant)
    scenario: Scenario = "static"

    @property
    def id(self) -> str:
        """The cell's name, its run folder's and record's: [scenario-]method-preset-n<count>-s<seed>
        [-variant], the scenario only where not static."""
        base = f"{self.method}-{self.preset}-n{self.n_demos}-s{self.seed}"
        if self.scenario != "static":
            base = f"{self.scenario}-{base}"
        return f"{base}-{self.variant}" if self.variant else base


@dataclass(frozen=True)
class GridConfig:
    """The grid; defaults are the paper's: four counts, five seeds, 100 evaluation episodes."""

    methods: tuple[MethodName, ...] = opt(("oracle", "bc", "hard-em", "lga"), "methods of the grid")
    demos: tuple[int, ...] = opt(PAPER_DEMOS, "numbers of demonstrations")
    seeds: tuple[int, ...] = opt((0, 1, 2, 3, 4), "seeds (each has its own dataset and training seed)")
    presets: tuple[PresetName, ...] = opt(("default",), "training presets (paper applies to lga only)")
    eval_episodes: int = opt(100, "evaluation episodes per cell, the same for every cell")
    threads: int = opt(1, "torch threads per cell, fixed so records do not depend on the backend")
    scenarios: tuple[Scenario, ...] = opt(("static",), "goal dynamics of the data (each its own datasets)")
    overrides: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields for every cell
    env: dict[str, Any] = field(default_factory=dict)  # EnvConfig fields for every dataset

    def __post_init__(self) -> None:
        for name, values, allowed in (("methods", self.methods, METHODS), ("presets", self.presets, PRESETS)):
            bad = [v for v in values if v not in allowed]
            if bad:
                raise InputError(f"--{name}: unknown {', '.join(map(str, bad))}; choose from "
                                 f"{', '.join(allowed)}")
        if any(n < 1 for n in self.demos):
            raise InputError(f"--demos {','.join(map(str, self.demos))}: every count must be at least 1")
        if any(s < 0 for s in self.seeds):
            raise InputError(f"--seeds {','.join(map(str, self.seeds))}: seeds must be >= 0")
        if self.eval_episodes < 1 or self.threads < 1:
            raise InputError("eval_episodes and threads must be at least 1")
        for scenario in self.scenarios:
            try:
                self.env_config(scenario)
            except (TypeError, ValueError) as e:
                raise InputError(f"--scenarios {scenario}: {e}") from None

    @property
    def variant(self) -> str:
        """'' for the paper's settings; otherwise a short hash of the settings that differ, so a
        cell id names every override and two grids never share a cell by accident."""
        changed: dict[str, Any] = {}
        if self.overrides:
            changed["overrides"] = self.overrides
        if self.eval_episodes != 100:
            changed["eval_episodes"] = self.eval_episodes
        if self.threads != 1:
            changed["threads"] = self.threads
        if self.env:
            changed["env"] = self.env
        if not changed:
            return ""
        text = json.dumps(changed, sort_keys=True, default=_jsonable)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def cells(self) -> list[Cell]:
        """Every cell of the grid, scenario-major, then seed, count, preset and method (the paper
        preset only with lga).

        Returns:
            The cells in that order.
        """
        return [Cell(m, p, n, s, self.variant, sc) for sc in self.scenarios for s in self.seeds
                for n in self.demos for p in self.presets for m in self.methods
                if not (p in LGA_ONLY_PRESETS and m != "lga")]

    def env_config(self, scenario: Scenario) -> EnvConfig:
        """The environment of a scenario's datasets: its recommended defaults, then `env`.

        Args:
            scenario: the goal dynamics.

        Returns:
            scenario_config(scenario, **env); an invalid field is a ValueError or TypeError.
        """
        return scenario_config(scenario, **self.env)

    def dataset_name(self, scenario: Scenario, seed: int) -> str:
        """data/<name>.npz: seed<s> for the paper's task, else prefixed by scenario and env hash.

        Args:
            scenario: the goal dynamics.
            seed: the grid seed.

        Returns:
            "seed<s>", "<scenario>-seed<s>", or "<scenario>-<8 hex of env>-seed<s>" with env fields.
        """
        if scenario == "static" and not self.env:
            return f"seed{seed}"
        if not self.env:
            return f"{scenario}-seed{seed}"
        env = hashlib.sha256(json.dumps(self.env, sort_keys=True).encode()).hexdigest()[:8]
        return f"{scenario}-{env}-seed{seed}"

    def train_config(self, cell: Cell) -> TrainConfig:
        """The training configuration of a cell: its method's preset with the cell's seed, the
        grid's threads and overrides.

        Args:
            cell: a cell of this grid.

        Returns:
            The TrainConfig.
        """
        return preset_config(cell.method, cell.preset, seed=cell.seed, threads=self.threads,
                             **self.overrides)


def _jsonable(value: Any) -> Any:
    return asdict(value) if hasattr(value, "__dataclass_fields__") else str(value)


QUICK = GridConfig(demos=(100, 500), seeds=(0, 1, 2), eval_episodes=100)

# Beyond the paper (issue 11): every scenario at 500 demonstrations, and little data on the
# paper's static task; the baselines with hard-em's Viterbi variant, lga with each posterior.
_DYNAMIC = GridConfig(methods=("oracle", "bc", "hard-em", "hard-em-viterbi", "lga"),
                      presets=("default", "episode", "step"), demos=(500,),
                      scenarios=("static", "swap", "moving", "relay"))
SUITES: dict[str, tuple[GridConfig, ...]] = {
    "dynamic": (_DYNAMIC, replace(_DYNAMIC, demos=(20, 50), scenarios=("static",))),
}


def git_commit(package: Path | None = None) -> str:
    """The commit of the lga checkout this code runs from ('-dirty' with local changes), or
    'unknown' when lga is installed outside its own repository (`package`: the lga folder).

    Args:
        package: the lga package folder; None: this module's folder.

    Returns:
        The 40-hex commit, with "-dirty" when tracked files changed; "unknown" without git, in
        another repository, or when git fails or takes over 5 s.
    """
    package = (package or Path(__file__).parent).resolve()

    def git(*args: str) -> str:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=5, cwd=package)
        return out.stdout.strip() if out.returncode == 0 else ""

    try:
        top = git("rev-parse", "--show-toplevel")
        if not top or (Path(top) / "src" / "lga").resolve() != package:
            return "unknown"  # some other repository (or none) holds this installed copy
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return (commit + ("-dirty" if dirty else "")) if commit else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def dataset_path(results: Path, seed: int, grid: GridConfig | None = None,
                 scenario: Scenario = "static") -> Path:
    """Where the dataset of a (scenario, seed) lives in a results folder.

    Args:
        results: the results folder.
        seed: the grid seed.
        grid: the grid (its env settings name the file); None: the default grid.
        scenario: the goal dynamics.

    Returns:
        RESULTS/data/<GridConfig.dataset_name>.npz.
    """
    return results / "data" / f"{(grid or GridConfig()).dataset_name(scenario, seed)}.npz"


def run_path(results: Path, cell: Cell) -> Path:
    """A cell's run folder.

    Args:
        results: the results folder.
        cell: the cell.

    Returns:
        RESULTS/runs/<cell id>.
    """
    return results / "runs" / cell.id


def record_path(results: Path, cell: Cell) -> Path:
    """A cell's record.

    Args:
        results: the results folder.
        cell: the cell.

    Returns:
        RESULTS/cells/<cell id>.json.
    """
    return results / "cells" / f"{cell.id}.json"


def seed_dataset(results: Path, grid: GridConfig, scenario: Scenario, seed: int,
                 episodes: int) -> Demonstrations:
    """The first `episodes` episodes of the (scenario, seed) dataset, generating or extending it.

    Generation is prefix-stable, so extending the file keeps every episode a finished cell
    trained on; a file that is not the prefix of what this lga generates is refused. A format-1
    file (written before format 2) is extended in format 1, so the records naming it still hold.

    Args:
        results: the results folder.
        grid: the grid (its env settings).
        scenario: the goal dynamics.
        seed: the grid seed (generated with DATA_SEED_OFFSET + seed).
        episodes: how many episodes are needed.

    Returns:
        The first `episodes` episodes, hidden labels included (for the monitor and oracle);
        the file on disk holds at least that many afterwards.

    Raises:
        InputError: the file on disk is damaged, or not a prefix of what this lga generates.
    """
    path = dataset_path(results, seed, grid, scenario)
    if path.is_file():
        have = Demonstrations.load(path, field=f"dataset of seed {seed}")
        if have.n_episodes >= episodes:
            return have.subset(episodes)
    else:
        have = None
    demos = generate_demonstrations(episodes, seed=DATA_SEED_OFFSET + seed,
                                    env_config=grid.env_config(scenario))
    if have is not None and have.version == 1:
        demos = demos.as_v1()  # a format-1 folder stays format 1: its cells' checksums hold
    if have is not None and checksum(demos.subset(have.n_episodes).arrays()) != checksum(have.arrays()):
        raise InputError(f"{path}: not the data this lga version generates for seed {seed} (made by "
                         "another version?); use a new --out folder")
    demos.save(path)
    return demos


def prepare_datasets(results: Path, grid: GridConfig) -> None:
    """Generate each (scenario, seed) dataset once, with as many episodes as the largest count.

    Args:
        results: the results folder.
        grid: the grid.
    """
    for scenario in grid.scenarios:
        for seed in grid.seeds:
            seed_dataset(results, grid, scenario, seed, max(grid.demos))


def cell_data(results: Path, grid: GridConfig, cell: Cell) -> Demonstrations:
    """A cell's training data: the first n_demos episodes of its (scenario, seed) dataset.

    Args:
        results: the results folder (its datasets prepared).
        grid: the grid.
        cell: the cell.

    Returns:
        The demonstrations, labels included (the trainer hands learners the unlabelled view).
    """
    return Demonstrations.load(dataset_path(results, cell.seed, grid, cell.scenario)).subset(cell.n_demos)


def run_cell(results: str, grid: GridConfig, cell: Cell, wait: bool = False) -> dict[str, Any] | None:
    """Claim one cell, train (or resume) and evaluate it in its run folder; writes and returns
    its record. None if another process holds the cell (with `wait`: wait for it instead, then
    return its record, or finish the cell if that process died).

    Args:
        results: the results folder, as a string (it crosses to pool and Ray workers).
        grid: the grid.
        cell: the cell to run.
        wait: block on a cell another process holds instead of returning None.

    Returns:
        The cell's record, or None when another process holds it and not `wait`.
    """
    torch.set_num_threads(grid.threads)
    root = Path(results)
    run_dir = run_path(root, cell)
    try:
        with hold(run_dir, f"lga reproduce, cell {cell.id}", wait=wait):
            if record_path(root, cell).is_file():  # finished by another process meanwhile
                return read_record(record_path(root, cell))
            return _run_claimed_cell(root, grid, cell, run_dir)
    except InUse:
        return None


def _run_claimed_cell(root: Path, grid: GridConfig, cell: Cell, run_dir: Path) -> dict[str, Any]:
    demos = cell_data(root, grid, cell)
    cfg = grid.train_config(cell)
    t0 = time.perf_counter()
    if not is_finished(run_dir):
        train(demos, cfg, run_dir=run_dir, resume=(run_dir / CHECKPOINT).is_file(),
              monitor=label_monitor(demos))
    run = load_run(run_dir)
    metrics = read_metrics(run_dir)
    train_seconds = float(metrics[-1]["seconds"]) if metrics else time.perf_counter() - t0
    env_config, expert_config = run_env(run)
    ev = evaluate(run.model, env_config, episodes=grid.eval_episodes, seed=EVAL_SEED,
                  expert_config=expert_config)
    last = metrics[-1]
    record = {
        "cell": cell.id, **asdict(cell),
        "normalised_reward": ev["normalised_reward"], "normalised_vs_zero": ev["normalised_vs_zero"],
        "success": ev["policy"]["success"], "final_distance": ev["policy"]["final_distance"],
        "collisions": ev["policy"]["collisions"], "team_reward": ev["policy"]["team_reward"],
        "expert_team_reward": ev["expert"]["team_reward"], "expert_success": ev["expert"]["success"],
        "random_team_reward": ev["random_init"]["team_reward"],
        "zero_team_reward": ev["zero_action"]["team_reward"],
        "acc_step": float(last.get("acc_step", math.nan)),
        "acc_episode": float(last.get("acc_episode", math.nan)),
        "acc_near_switch": (last["acc_near_switch"] if math.isfinite(last.get("acc_near_switch", math.nan))
                            else None),  # only where goals switch
        "iterations": len(metrics), "train_seconds": round(train_seconds, 2),
        "data_sha256": run.info["data"]["sha256"], "n_goals": demos.n_goals,
        "dataset": dataset_path(root, cell.seed, grid, cell.scenario).relative_to(root).as_posix(),
        "record_version": RECORD_VERSION, "git_commit": git_commit(),
        "versions": json.dumps({"lga": __version__, "torch": torch.__version__, "numpy": np.__version__,
                                "python": platform.python_version()}),
        "config": json.dumps(cfg.to_dict(), sort_keys=True),
    }
    with atomic_write(record_path(root, cell), "w") as f:
        json.dump(record, f, indent=2)
    return record


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int, use_prctl: bool = True) -> None:
    """End this process when process `parent` ends, however it ends (kill -9 included).

    Linux: the kernel sends SIGKILL on the parent's death (prctl PR_SET_PDEATHSIG). Elsewhere,
    or if that fails, a watchdog thread polls the parent's id. A parent already gone when this
    runs ends the process at once.

    Args:
        parent: the parent's PID.
        use_prctl: try prctl first (False forces the watchdog, for tests).
    """
    armed = False
    if use_prctl and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent,), name="lga-parent-watchdog",
                         daemon=True).start()


def _watch_parent(parent: int, interval: float = 0.5) -> None:
    while os.getppid() == parent:
        time.sleep(interval)
    os._exit(1)


def _init_worker(threads: int, parent: int | None) -> None:
    """A pool worker: fixed torch threads, Ctrl-C left to the parent (which ends the pool), and
    no life beyond its parent's."""
    torch.set_num_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent if parent is not None else os.getppid())


def done_cells(results: Path) -> set[str]:
    """The ids of the cells with a record (not checked).

    Args:
        results: the results folder.

    Returns:
        The stems of RESULTS/cells/*.json.
    """
    return {p.stem for p in (results / "cells").glob("*.json")}


RECORD_SCHEMA: dict[str, Any] = {
    "cell": str, "method": str, "preset": str, "n_demos": int, "seed": int, "variant": str,
    **{k: NAN_OK for k in ("normalised_reward", "normalised_vs_zero", "success", "final_distance",
                           "collisions", "team_reward", "expert_team_reward", "expert_success",
                           "random_team_reward", "zero_team_reward", "acc_step", "acc_episode")},
    "iterations": int, "train_seconds": float, "data_sha256": str, "n_goals": int, "scenario": str,
    "dataset": str, "acc_near_switch": (float, None),
    "record_version": int, "git_commit": str, "versions": str, "config": str,
}
RECORD_REQUIRED = ("cell", "method", "preset", "n_demos", "seed", "normalised_reward",
                   "normalised_vs_zero", "success", "acc_step", "acc_episode", "train_seconds")
MAX_RECORD_BYTES = 1024**2


def check_record(record: Any, where: str, fix: str) -> dict[str, Any]:
    """A cell record with every field the tables and figures read, of the right type.

    Args:
        record: a parsed record.
        where: its name in the message.
        fix: what the user should do, appended to the message.

    Returns:
        `record` itself, once it fits RECORD_SCHEMA, has RECORD_REQUIRED and a known method
        and preset.

    Raises:
        InputError: it does not.
    """
    validate(record, RECORD_SCHEMA, where, fix)
    require(record, RECORD_REQUIRED, where, fix)
    for key, allowed in (("method", METHODS), ("preset", PRESETS)):
        if record[key] not in allowed:
            raise InputError(f"{where}: {key}={record[key]!r} is none of {', '.join(allowed)}; {fix}")
    return record


def read_record(path: Path) -> dict[str, Any]:
    """Read and check one cell record (NaN accepted: accuracies of unlabelled data).

    Args:
        path: RESULTS/cells/<cell>.json.

    Returns:
        The record.

    Raises:
        InputError: unreadable, over 1 MiB, invalid JSON, or a record check_record refuses.
    """
    fix = "delete it to re-run that cell"
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_RECORD_BYTES + 1)
    except OSError as e:
        raise InputError(f"{path}: unreadable cell record ({e.strerror}); {fix}") from None
    if len(text) > MAX_RECORD_BYTES:
        raise InputError(f"{path}: cell record larger than 1 MiB; {fix}")
    return check_record(parse_json(text, f"{path}: damaged cell record", fix, nan_ok=True),
                        f"{path}: damaged cell record", fix)


def load_records(results: Path) -> list[dict[str, Any]]:
    """Every cell record of a results folder, checked.

    Args:
        results: the results folder.

    Returns:
        The records in file-name order.

    Raises:
        InputError: a damaged record.
    """
    return [read_record(p) for p in sorted((results / "cells").glob("*.json"))]


def check_finished(results: Path, grid: GridConfig, cells: list[Cell]) -> list[Cell]:
    """The cells still to run; a finished cell made on other data than the grid's is refused.

    Args:
        results: the results folder (its datasets prepared).
        grid: the grid.
        cells: the grid's cells.

    Returns:
        The cells without a record, in the given order.

    Raises:
        InputError: a record of an older version, or one whose data_sha256 is not that of the
            unlabelled data the grid gives the cell now.
    """
    todo = []
    datasets: dict[tuple[Scenario, int], Demonstrations] = {}
    for cell in cells:
        path = record_path(results, cell)
        if not path.is_file():
            todo.append(cell)
            continue
        record = read_record(path)
        key = (cell.scenario, cell.seed)
        if key not in datasets:
            datasets[key] = Demonstrations.load(dataset_path(results, cell.seed, grid, cell.scenario))
        want = checksum(datasets[key].subset(cell.n_demos).unlabeled().arrays())
        if record.get("record_version") != RECORD_VERSION or record.get("data_sha256") != want:
            raise InputError(f"{path}: this finished cell was trained on other data than the grid "
                             f"gives it now (seed {cell.seed}, {cell.n_demos} demonstrations); use a "
                             "new --out folder, or delete the cell's record and run folder")
    return todo


def write_tables(results: Path) -> list[dict[str, Any]]:
    """Rebuild results.csv and results.json from the cell records.

    Holds the results folder's lock (waiting for it), so concurrent grids do not interleave.

    Args:
        results: the results folder.

    Returns:
        The records written (none written when there are none).
    """
    with hold(results, "lga reproduce, tables", wait=True):
        return _write_tables(results)


def _write_tables(results: Path) -> list[dict[str, Any]]:
    records = load_records(results)
    if not records:
        return records
    # Records written by an older lga may lack a newer field: the header is the union, in order
    # of first appearance, and a missing value is an empty cell.
    fields = list(dict.fromkeys(key for record in records for key in record))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(records)
    with atomic_write(results / "results.csv", "w") as f:
        f.write(buf.getvalue())
    with atomic_write(results / "results.json", "w") as f:
        json.dump(records, f, indent=2)
    return records


def _run_local(results: Path, grid: GridConfig, cells: list[Cell], workers: int,
               on_done: Callable[[Cell, dict[str, Any] | None], None]) -> None:
    if workers <= 1:
        for cell in cells:
            on_done(cell, run_cell(str(results), grid, cell))
        return
    # fork on Linux: the workers' parent is this process, whose death they are armed against.
    linux = sys.platform.startswith("linux")
    context = multiprocessing.get_context("fork") if linux else None
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                               initargs=(grid.threads, os.getpid() if linux else None))
    try:
        pending = {pool.submit(run_cell, str(results), grid, c): c for c in cells}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                cell = pending.pop(fut)
                try:
                    record = fut.result()
                except BrokenProcessPool:
                    raise InputError(f"a worker process died while running cell {cell.id} (killed, or out "
                                     "of memory?); run the same command again: finished cells are kept "
                                     "and the others resume") from None
                on_done(cell, record)
    except BaseException:
        # Ctrl-C or a failed cell: end the workers now instead of waiting for their cells
        # (their run folders stay resumable). There is no public way to do this before 3.14.
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.kill()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_ray(results: Path, grid: GridConfig, cells: list[Cell], address: str | None,
             workers: int, on_done: Callable[[Cell, dict[str, Any] | None], None]) -> None:
    try:
        import ray
    except ImportError:
        raise InputError("--backend ray: ray is not installed; pip install 'lga[ray]'") from None
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": max(workers, 1)}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=1)(run_cell)
        refs = {remote.remote(str(results), grid, c): c for c in cells}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                on_done(refs.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def record_invocation(results: Path, grid: GridConfig) -> None:
    """Append this grid to RESULTS_DIR/grid.json, the list of every grid run into the folder.

    Args:
        results: the results folder.
        grid: the grid being run (written with its variant, lga version, commit and start time).
    """
    path = results / "grid.json"
    history: list[Any] = []
    if path.is_file():
        try:
            loaded = json.loads(path.read_text())
            history = loaded if isinstance(loaded, list) else [loaded]
        except (OSError, UnicodeDecodeError, ValueError):
            history = []  # the log is informational; a damaged one is started afresh
    entry = {"grid": json.loads(json.dumps(asdict(grid), default=_jsonable)), "variant": grid.variant,
             "lga": __version__, "git_commit": git_commit(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    with atomic_write(path, "w") as f:
        json.dump([*history, entry], f, indent=2)


def sweep_results(results: Path) -> None:
    """Remove the temporary files killed processes left in a results folder (only ours).

    Args:
        results: the results folder: itself, cells/, data/ and every runs/<cell>/ are swept.
    """
    for folder in (results, results / "cells", results / "data"):
        sweep_temp(folder)
    runs = results / "runs"
    if runs.is_dir():
        for run in runs.iterdir():
            sweep_temp(run)


def reproduce(results_dir: str | Path, grid: GridConfig, backend: Backend = "local", workers: int = 1,
              address: str | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Run every cell of the grid not yet done; returns all records.

    Args:
        results_dir: the results folder (created).
        grid: the grid.
        backend: "local" (this process, or a process pool) or "ray".
        workers: cells at a time (local: pool processes; ray: CPUs of a local cluster).
        address: a Ray cluster to join; None starts a local one.
        progress: show a progress bar.

    Returns:
        Every record of the folder (results.json), other grids' included.

    Raises:
        InputError: no cells, a bad --out, a damaged record, a cell made on other data, an
            unknown backend, ray missing, or a worker process that died.
    """
    results = Path(results_dir)
    cells = grid.cells()
    if not cells:
        raise InputError(f"no cells to run: the paper preset applies only to lga (methods "
                         f"{', '.join(grid.methods)}, presets {', '.join(grid.presets)}); add "
                         "--methods lga or --presets default")
    # Everything that can refuse runs before anything is written (grid.json included).
    check_target(results, "--out")
    if results.exists() and not results.is_dir():
        raise InputError(f"--out {results}: is a file; give a folder for the results")
    for cell in cells:
        if record_path(results, cell).is_file():
            read_record(record_path(results, cell))
    with hold(results / "data", "lga reproduce, datasets", wait=True):
        prepare_datasets(results, grid)
    todo = check_finished(results, grid, cells)
    (results / "cells").mkdir(parents=True, exist_ok=True)
    sweep_results(results)
    with hold(results, "lga reproduce", wait=True):
        record_invocation(results, grid)
    bar = tqdm(total=len(cells), initial=len(cells) - len(todo), desc="cells",
               unit="cell", disable=not progress)

    remaining = list(todo)  # in submission order: the first `workers` of them are running
    elsewhere: list[Cell] = []  # cells another process holds

    def show(last: str = "") -> None:
        running = ", ".join(c.id for c in remaining[:max(workers, 1)])
        bar.set_postfix_str(f"running {running}" + (f" | last {last}" if last else ""))

    def on_done(cell: Cell, record: dict[str, Any] | None) -> None:
        remaining.remove(cell)
        if record is None:
            elsewhere.append(cell)
            return
        bar.update(1)
        show(f"{cell.id}: norm {record['normalised_reward']:.3f}")
        write_tables(results)

    if todo:
        show()
    if backend == "local":
        _run_local(results, grid, todo, workers, on_done)
    elif backend == "ray":
        _run_ray(results, grid, todo, address, workers, on_done)
    else:
        raise InputError(f"--backend {backend}: use local or ray")
    for cell in elsewhere:  # wait for the other process's cells; finish those whose owner died
        bar.set_postfix_str(f"waiting for {cell.id} (another process)")
        run_cell(str(results), grid, cell, wait=True)
        bar.update(1)
    bar.close()
    return write_tables(results)


def summarise(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and 95 % confidence half-width (Student t) per (method, preset, n_demos).

    Records are grouped by (scenario, n_demos, method, preset, variant): grids with other
    settings (overrides, env) in one folder stay apart.

    Args:
        records: cell records.

    Returns:
        One row per group (scenarios in the order static, swap, moving, relay, then others):
        its keys ("variant" only where not the default grid's), "seeds" (records in it), and
        for each of normalised_reward, normalised_vs_zero, success, acc_step, acc_episode and
        train_seconds the mean and "<key>_ci" (NaN with one record).
    """
    from scipy import stats

    groups: dict[tuple[str, int, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        group = (str(r.get("scenario", "static")), int(r["n_demos"]), r["method"], r["preset"],
                 str(r.get("variant", "")))
        groups.setdefault(group, []).append(r)
    rows = []
    order = {s: i for i, s in enumerate(("static", "swap", "moving", "relay"))}
    for (scenario, n, method, preset, variant), rs in sorted(groups.items(),
                                                            key=lambda kv: (order.get(kv[0][0], 9), kv[0])):
        row: dict[str, Any] = {"scenario": scenario, "method": method, "preset": preset, "n_demos": n,
                               **({"variant": variant} if variant else {}), "seeds": len(rs)}
        for key in ("normalised_reward", "normalised_vs_zero", "success", "acc_step", "acc_episode",
                    "train_seconds"):
            x = np.array([float(r[key]) for r in rs])
            half = (float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
                    if len(x) > 1 else float("nan"))
            row[key] = float(x.mean())
            row[key + "_ci"] = half
        rows.append(row)
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The README's results table of `summarise` rows.

    Args:
        rows: summarise's rows.

    Returns:
        A Markdown table, one line per row, with a scenario column only where a row is not static
        (where rows come from grids of different settings, each one's variant in brackets after
        the preset).
    """
    scenarios = len({r["scenario"] for r in rows}) > 1 or any(r["scenario"] != "static" for r in rows)
    several = len({r.get("variant", "") for r in rows}) > 1  # grids of other settings side by side
    lines = [("| scenario " if scenarios else "") + "| demos | method | preset | seeds | normalised reward "
             "| vs zero-action | success | acc/step | acc/episode | train s |",
             ("|---" if scenarios else "") + "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            (f"| {r['scenario']} " if scenarios else "") +
            f"| {r['n_demos']} | {r['method']} | {r['preset']}"
            + (f" [{r.get('variant') or 'default grid'}]" if several else "") + f" | {r['seeds']} | "
            f"{r['normalised_reward']:.3f} ± {r['normalised_reward_ci']:.3f} | "
            f"{r['normalised_vs_zero']:.3f} ± {r['normalised_vs_zero_ci']:.3f} | "
            f"{r['success']:.3f} ± {r['success_ci']:.3f} | {r['acc_step']:.3f} | {r['acc_episode']:.3f} | "
            f"{r['train_seconds']:.0f} |")
    return "\n".join(lines)

