"""The paper's experiment (Section 4, Appendix C) as a resumable grid of cells.

A cell is one (method, preset, number of demonstrations, seed). Each seed has one dataset,
generated once and shared by every method and count (a count takes its first episodes).
Every finished cell writes one record atomically to RESULTS_DIR/cells/<cell>.json, and the
tables results.csv / results.json are rebuilt from those, so an interrupted sweep resumes where
it stopped and an interrupted cell leaves no partial record.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from lga import __version__
from lga.config import EnvConfig, TrainConfig, preset_config
from lga.data import Demonstrations
from lga.errors import InputError
from lga.evaluate import evaluate, label_monitor
from lga.generate import generate_demonstrations
from lga.io import atomic_write
from lga.train import save_checkpoint, train

PAPER_DEMOS = (500, 1500, 2500, 3500)
DATA_SEED_OFFSET = 1000  # dataset of seed s is generated with seed 1000 + s
EVAL_SEED = 2024  # every cell is evaluated on the same 100 episodes


@dataclass(frozen=True)
class Cell:
    method: str
    preset: str
    n_demos: int
    seed: int

    @property
    def id(self) -> str:
        return f"{self.method}-{self.preset}-n{self.n_demos}-s{self.seed}"


@dataclass(frozen=True)
class GridConfig:
    """The grid; defaults are the paper's: four counts, five seeds, 100 evaluation episodes."""

    methods: tuple[str, ...] = ("oracle", "bc", "hard-em", "lga")
    demos: tuple[int, ...] = PAPER_DEMOS
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    presets: tuple[str, ...] = ("default",)
    eval_episodes: int = 100
    threads: int = 1  # torch threads per worker, fixed so records do not depend on the backend
    overrides: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields for every cell

    def cells(self) -> list[Cell]:
        return [Cell(m, p, n, s) for s in self.seeds for n in self.demos
                for p in self.presets for m in self.methods
                if not (p == "paper" and m not in ("lga",))]

    def train_config(self, cell: Cell) -> TrainConfig:
        return preset_config(cell.method, cell.preset, seed=cell.seed, threads=self.threads,
                             **self.overrides)


QUICK = GridConfig(demos=(100, 500), seeds=(0, 1, 2), eval_episodes=100)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def dataset_path(results: Path, seed: int) -> Path:
    return results / "data" / f"seed{seed}.npz"


def prepare_datasets(results: Path, grid: GridConfig) -> None:
    """Generate each seed's dataset once (as many episodes as the largest count)."""
    for seed in grid.seeds:
        path = dataset_path(results, seed)
        if path.is_file():
            demos = Demonstrations.load(path)
            if demos.n_episodes >= max(grid.demos):
                continue
        generate_demonstrations(max(grid.demos), seed=DATA_SEED_OFFSET + seed).save(path)


def run_cell(results: str, grid: GridConfig, cell: Cell) -> dict[str, Any]:
    """Train and evaluate one cell; writes its model and its record, returns the record."""
    torch.set_num_threads(grid.threads)
    root = Path(results)
    demos = Demonstrations.load(dataset_path(root, cell.seed)).subset(cell.n_demos)
    cfg = grid.train_config(cell)
    t0 = time.perf_counter()
    result = train(demos, cfg, monitor=label_monitor(demos))
    train_seconds = time.perf_counter() - t0
    ev = evaluate(result.model, EnvConfig(), episodes=grid.eval_episodes, seed=EVAL_SEED)
    save_checkpoint(root / "models" / f"{cell.id}.pt",
                    {"model": result.model.state_dict(), "in_dim": result.model.in_dim,
                     "train": cfg.to_dict()})
    last = result.metrics[-1]
    record = {
        "cell": cell.id, **asdict(cell),
        "normalised_reward": ev["normalised_reward"], "normalised_vs_zero": ev["normalised_vs_zero"],
        "success": ev["policy"]["success"], "final_distance": ev["policy"]["final_distance"],
        "collisions": ev["policy"]["collisions"], "team_reward": ev["policy"]["team_reward"],
        "expert_team_reward": ev["expert"]["team_reward"], "expert_success": ev["expert"]["success"],
        "random_team_reward": ev["random_init"]["team_reward"],
        "zero_team_reward": ev["zero_action"]["team_reward"],
        "acc_step": last.get("acc_step", float("nan")), "acc_episode": last.get("acc_episode", float("nan")),
        "iterations": len(result.metrics), "train_seconds": round(train_seconds, 2),
        "git_commit": git_commit(),
        "versions": json.dumps({"lga": __version__, "torch": torch.__version__, "numpy": np.__version__,
                                "python": platform.python_version()}),
        "config": json.dumps(cfg.to_dict(), sort_keys=True),
    }
    with atomic_write(root / "cells" / f"{cell.id}.json", "w") as f:
        json.dump(record, f, indent=2)
    return record


def _init_worker(threads: int) -> None:
    torch.set_num_threads(threads)


def done_cells(results: Path) -> set[str]:
    return {p.stem for p in (results / "cells").glob("*.json")}


def load_records(results: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((results / "cells").glob("*.json"))]


def write_tables(results: Path) -> list[dict[str, Any]]:
    """Rebuild results.csv and results.json from the cell records."""
    records = load_records(results)
    if not records:
        return records
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(records[0]))
    w.writeheader()
    w.writerows(records)
    with atomic_write(results / "results.csv", "w") as f:
        f.write(buf.getvalue())
    with atomic_write(results / "results.json", "w") as f:
        json.dump(records, f, indent=2)
    return records


def _run_local(results: Path, grid: GridConfig, cells: list[Cell], workers: int,
               on_done: Callable[[Cell, dict[str, Any]], None]) -> None:
    if workers <= 1:
        for cell in cells:
            on_done(cell, run_cell(str(results), grid, cell))
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                             initargs=(grid.threads,)) as pool:
        pending = {pool.submit(run_cell, str(results), grid, c): c for c in cells}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                on_done(pending.pop(fut), fut.result())


def _run_ray(results: Path, grid: GridConfig, cells: list[Cell], address: str | None,
             workers: int, on_done: Callable[[Cell, dict[str, Any]], None]) -> None:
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


def reproduce(results_dir: str | Path, grid: GridConfig, backend: str = "local", workers: int = 1,
              address: str | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Run every cell of the grid not yet done; returns all records."""
    results = Path(results_dir)
    (results / "cells").mkdir(parents=True, exist_ok=True)
    with atomic_write(results / "grid.json", "w") as f:
        json.dump(asdict(grid), f, indent=2)
    prepare_datasets(results, grid)
    done = done_cells(results)
    todo = [c for c in grid.cells() if c.id not in done]
    bar = tqdm(total=len(grid.cells()), initial=len(grid.cells()) - len(todo), desc="cells",
               unit="cell", disable=not progress)

    remaining = list(todo)  # in submission order: the first `workers` of them are running

    def show(last: str = "") -> None:
        running = ", ".join(c.id for c in remaining[:max(workers, 1)])
        bar.set_postfix_str(f"running {running}" + (f" | last {last}" if last else ""))

    def on_done(cell: Cell, record: dict[str, Any]) -> None:
        remaining.remove(cell)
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
    bar.close()
    return write_tables(results)


def summarise(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and 95 % confidence half-width (Student t) per (method, preset, n_demos)."""
    from scipy import stats

    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["method"], r["preset"], int(r["n_demos"])), []).append(r)
    rows = []
    for (method, preset, n), rs in sorted(groups.items(), key=lambda kv: (kv[0][2], kv[0][0], kv[0][1])):
        row: dict[str, Any] = {"method": method, "preset": preset, "n_demos": n, "seeds": len(rs)}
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
    lines = ["| demos | method | preset | seeds | normalised reward | vs zero-action | success | "
             "acc/step | acc/episode | train s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['n_demos']} | {r['method']} | {r['preset']} | {r['seeds']} | "
            f"{r['normalised_reward']:.3f} ± {r['normalised_reward_ci']:.3f} | "
            f"{r['normalised_vs_zero']:.3f} ± {r['normalised_vs_zero_ci']:.3f} | "
            f"{r['success']:.3f} ± {r['success_ci']:.3f} | {r['acc_step']:.3f} | {r['acc_episode']:.3f} | "
            f"{r['train_seconds']:.0f} |")
    return "\n".join(lines)


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 2))
