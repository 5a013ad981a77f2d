"""Reproduce-grid speed: the default preset against another preset (the paper's, Appendix C,
unless --presets says otherwise), one run.

Runs the same reduced grid (lga, the given demonstration counts and seeds) once per preset in
this run, into a fresh results folder, and prints seconds per cell, the ratio other / default
and the quality of both (normalised reward, success, assignment accuracy), so speed is only
claimed at equal quality. `--presets default,episode` times the chain posterior against the
episode-tied one it replaced as the default. With --full it also times the full default grid
(4 methods x 4 counts x 5 seeds).

    .venv/bin/python benchmarks/reproduce.py                      # lga, 500 demos, seed 0
    .venv/bin/python benchmarks/reproduce.py --demos 500 --seeds 0,1 --workers 2
    .venv/bin/python benchmarks/reproduce.py --presets default,episode --demos 500,3500 --seeds 0,1
    .venv/bin/python benchmarks/reproduce.py --full --workers 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

from lga.experiments.grid import GridConfig
from lga.experiments.runner import reproduce


def timed(out: Path, grid: GridConfig, workers: int) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    records = reproduce(out, grid, workers=workers, progress=False)
    return time.perf_counter() - t0, records


def mean(records: list[dict], key: str, preset: str) -> float:
    xs = [float(r[key]) for r in records if r["preset"] == preset]
    return sum(xs) / len(xs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", default="500")
    p.add_argument("--seeds", default="0")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--presets", default="default,paper", help="the baseline first, then the other")
    p.add_argument("--full", action="store_true", help="also time the full default grid")
    p.add_argument("--out", default=None, help="results folder (default: a fresh temporary one)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="lga-bench-"))
    reduced = GridConfig(methods=("lga",), demos=tuple(int(v) for v in args.demos.split(",")),
                         seeds=tuple(int(v) for v in args.seeds.split(",")))
    print(f"results in {out}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    report: dict = {}
    presets = tuple(args.presets.split(","))
    for preset in presets:
        wall, records = timed(out, dataclasses.replace(reduced, presets=(preset,)), args.workers)
        report[preset] = {"wall_seconds": wall, "cells": len([r for r in records if r["preset"] == preset])}
        report[preset].update({k: mean(records, k, preset) for k in
                               ("train_seconds", "normalised_reward", "success", "acc_step")})
    print(f"{'preset':8s} {'cells':>5s} {'wall s':>8s} {'train s/cell':>13s} {'norm. reward':>13s} "
          f"{'success':>8s} {'acc/step':>9s}")
    for preset, r in report.items():
        print(f"{preset:8s} {r['cells']:5d} {r['wall_seconds']:8.1f} {r['train_seconds']:13.1f} "
              f"{r['normalised_reward']:13.3f} {r['success']:8.3f} {r['acc_step']:9.3f}")
    base, other = presets[0], presets[-1]
    ratio = report[other]["train_seconds"] / report[base]["train_seconds"]
    print(f"{other} / {base} train time per cell: {ratio:.2f}x")
    report[f"ratio_{other}_over_{base}"] = ratio
    if args.full:
        wall, records = timed(out / "full", GridConfig(), args.workers)
        report["full_default_grid"] = {"wall_seconds": wall, "cells": len(records)}
        print(f"full default grid: {len(records)} cells in {wall / 60:.1f} min with {args.workers} workers")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
