"""The compute floor of a finished reproduce grid: the least time its decoder matmuls can take.

For each cell of a results folder (`lga reproduce --out RESULTS`) it reads what the cell ran
from its record (cells/*.json: method, preset, variant, scenario) and its run folder: the
decoder's layer shapes (model.pt), the Adam updates of every M-step and the E-steps
(metrics.csv), the scored rows per E-step (T N C from config.json). It counts the multiply-adds
no implementation of that training can avoid, and divides them by a matmul rate measured in
this run on one thread (the best of `--rounds`), at the M-step's shape ([batch, h] @ [h, h])
and at the E-step's ([SCORE_ROWS, h] @ [h, h], lga.methods.base; the E-step at the faster of
the two, as its chunk size is free); elementwise work, the posterior, evaluation and data
movement are left out, so the floor is below any real run. It prints, per method and
demonstration count, the floor in core-seconds beside the cells' measured training seconds,
the whole grid's floor in wall minutes on `--cores` cores next to `--target` minutes, and for
comparison the same multiply-adds at the bfloat16 matmul rate (lga trains in float32).

Per Adam update of B rows through layers of (in, out): the forward B sum(in out), the weight
gradients as many again, and the input gradients of every layer but the first. Per E-step the
decoder's first layer is split (lga.models.GaussianPolicy.score_goals): an observation part per
agent-step, a goal part per (step, goal), and the later layers per scored (step, agent, goal)
row. An EM method's first M-step runs on uniform weights, without an E-step.

    .venv/bin/python benchmarks/grid_floor.py RESULTS
    .venv/bin/python benchmarks/grid_floor.py RESULTS --methods lga,bc,oracle --demos 500,3500
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import time
from collections import defaultdict
from pathlib import Path

import torch

from lga.config import EM_METHODS, TrainConfig
from lga.methods.base import SCORE_ROWS


def matmul_rate(rows: int, hidden: int, rounds: int, dtype: torch.dtype = torch.float32) -> float:
    """FLOP/s of [rows, h] @ [h, h] on the current thread count, the best of rounds (a floor must
    not be raised by a round that another process slowed).
    """
    a, b = torch.randn(rows, hidden, dtype=dtype), torch.randn(hidden, hidden, dtype=dtype)
    out = torch.empty(rows, hidden, dtype=dtype)
    repeats = max(1, int(2e9 / (2 * rows * hidden * hidden)))  # ~2 GFLOP per round
    for _ in range(3):
        torch.mm(a, b, out=out)
    rates = []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b, out=out)
        rates.append(2 * rows * hidden * hidden * repeats / (time.perf_counter() - t))
    return max(rates)


def layer_shapes(run: Path) -> list[tuple[int, int]]:
    """(in, out) of the decoder's linear layers, in order, from model.pt's state_dict."""
    state = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    state = state.get("model", state)
    weights = [v for k, v in state.items() if k.endswith("weight") and v.ndim == 2]
    return [(int(w.shape[1]), int(w.shape[0])) for w in weights]


def cell_macs(run: Path) -> dict[str, float]:
    """Multiply-adds of a cell's M-steps and E-steps, and its measured training seconds."""
    info = json.loads((run / "config.json").read_text())
    train, data = info["train"], info["data"]
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    layers = layer_shapes(run)
    fwd = sum(i * o for i, o in layers)
    per_update = train["batch_size"] * (2 * fwd + sum(i * o for i, o in layers[1:]))
    updates = sum(int(r["m_steps"]) for r in rows)
    n, k, episodes = data["n_agents"], data["n_goals"], data["episodes"]
    steps = episodes * data["horizon"]
    c = TrainConfig.from_dict(train).candidate_count(k) or k  # as training read the run's config
    goal_in = 2  # the goal's coordinates: the first layer's last inputs
    first_in, hidden = layers[0]
    per_estep = (steps * n * (first_in - goal_in) * hidden + steps * k * goal_in * hidden
                 + steps * n * c * sum(i * o for i, o in layers[1:]))
    e_steps = len(rows) - 1 if train["method"] in EM_METHODS else 0
    return {"update_macs": float(per_update * updates), "estep_macs": float(per_estep * e_steps),
            "updates": updates, "e_steps": e_steps, "seconds": float(rows[-1]["seconds"]),
            "hidden": hidden, "batch": train["batch_size"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path)
    p.add_argument("--methods", default="lga,bc,oracle,hard-em", help="the Fig. 2 grid's methods")
    p.add_argument("--demos", default="500,1500,2500,3500")
    p.add_argument("--preset", default="default")
    p.add_argument("--cores", type=int, default=2)
    p.add_argument("--target", type=float, default=5.0, help="minutes of wall time to compare with")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    methods, demos = args.methods.split(","), [int(v) for v in args.demos.split(",")]
    cells: dict[tuple[str, int], list[dict[str, float]]] = defaultdict(list)
    for record_file in sorted((args.results / "cells").glob("*.json")):
        r = json.loads(record_file.read_text())
        run = args.results / "runs" / r["cell"]
        if (r["method"] in methods and int(r["n_demos"]) in demos and r["preset"] == args.preset
                and not r.get("variant") and (r.get("scenario") or "static") == "static"
                and (run / "model.pt").is_file()):
            cells[(r["method"], int(r["n_demos"]))].append(cell_macs(run))
    if not cells:
        raise SystemExit(f"{args.results}/runs: no finished cells of {methods} at {demos}")
    any_cell = next(iter(cells.values()))[0]
    h, batch = int(any_cell["hidden"]), int(any_cell["batch"])
    load = [os.getloadavg()[0]]
    rate_m = matmul_rate(batch, h, args.rounds)
    rate_e = matmul_rate(SCORE_ROWS, h, args.rounds)
    rate_estep = max(rate_e, rate_m)
    rate_bf16 = max(matmul_rate(batch, h, args.rounds, torch.bfloat16),
                    matmul_rate(SCORE_ROWS, h, args.rounds, torch.bfloat16))
    load.append(os.getloadavg()[0])
    print(f"torch {torch.__version__}, 1 thread, {os.cpu_count()} CPUs, "
          f"load average {load[0]:.2f} -> {load[1]:.2f}")
    print(f"matmul rate (best of {args.rounds}): [{batch}, {h}] @ [{h}, {h}] {rate_m / 1e9:.1f} GFLOP/s, "
          f"[{SCORE_ROWS}, {h}] @ [{h}, {h}] {rate_e / 1e9:.1f} GFLOP/s")
    print(f"\n{'method':<16}{'demos':>6}{'cells':>6}{'updates':>9}{'E-steps':>8}"
          f"{'floor s':>9}{'measured s':>11}{'measured/floor':>15}")
    total_floor = total_measured = 0.0
    per_cell_floor: dict[tuple[str, int], float] = {}
    for (method, episodes), group in sorted(cells.items()):
        floor = sum(2 * c["update_macs"] / rate_m + 2 * c["estep_macs"] / rate_estep for c in group)
        measured = sum(c["seconds"] for c in group)
        per_cell_floor[(method, episodes)] = floor / len(group)
        total_floor += floor
        total_measured += measured
        print(f"{method:<16}{episodes:>6}{len(group):>6}{statistics.mean(c['updates'] for c in group):>9.0f}"
              f"{statistics.mean(c['e_steps'] for c in group):>8.1f}{floor:>9.1f}{measured:>11.1f}"
              f"{measured / floor:>14.2f}x")
    count = sum(len(g) for g in cells.values())
    minutes = total_floor / args.cores / 60
    print(f"\n{count} cells: floor {total_floor:.0f} core-s = {minutes:.1f} min on {args.cores} cores "
          f"(target {args.target:g} min: the floor is {minutes / args.target:.2f}x it); "
          f"measured training {total_measured:.0f} core-s ({total_measured / total_floor:.2f}x the floor)")
    macs = sum(c["update_macs"] + c["estep_macs"] for g in cells.values() for c in g)
    print(f"the same multiply-adds at the bfloat16 matmul rate ({rate_bf16 / 1e9:.1f} GFLOP/s; lga trains in "
          f"float32): {2 * macs / rate_bf16 / args.cores / 60:.1f} min on {args.cores} cores")
    for method in methods:
        lo, hi = per_cell_floor.get((method, min(demos))), per_cell_floor.get((method, max(demos)))
        if lo and hi:
            print(f"{method}: a {max(demos)}-demonstration cell's floor is {hi / lo:.2f}x "
                  f"a {min(demos)}-demonstration cell's")


if __name__ == "__main__":
    main()
