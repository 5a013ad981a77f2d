"""Running a grid: each cell claimed by its run folder's lock, trained, evaluated and recorded;
local (in process or a pool) and Ray backends; pool workers that die with their parent.

Two `lga reproduce` processes on one folder share the cells instead of training each twice: a
process skips the cells another holds, and at the end waits for them (and finishes any whose
owner died).
"""

from __future__ import annotations

import ctypes
import json
import math
import multiprocessing
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from lga import __version__
from lga.errors import InputError
from lga.evaluation import evaluate, label_monitor
from lga.experiments.grid import (
    EVAL_SEED,
    Cell,
    GridConfig,
    cell_data,
    dataset_path,
    prepare_datasets,
    record_path,
    run_path,
)
from lga.experiments.records import (
    RECORD_VERSION,
    check_finished,
    git_commit,
    read_record,
    record_invocation,
    sweep_results,
    write_tables,
)
from lga.io import atomic_write, check_target
from lga.lock import InUse, hold
from lga.progress import ProgressBar
from lga.runs import CHECKPOINT, is_finished, load_run, read_metrics, run_env
from lga.trainer import train

Backend = Literal["local", "ray"]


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
        "ece": float(last["ece"]) if math.isfinite(last.get("ece", math.nan)) else None,  # where labelled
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
    no life beyond its parent's.
    """
    torch.set_num_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent if parent is not None else os.getppid())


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
    bar = ProgressBar(total=len(cells), initial=len(cells) - len(todo), desc="cells",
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
