"""Training time of one grid cell, this checkout against a git ref, interleaved.

Each round trains the same cell (`lga train` on the same dataset, one torch thread) once with
this checkout's code and once with REF's (exported with `git archive` and put first on
PYTHONPATH), in alternating order, and reports the median seconds of each and their ratio, with
the 1-minute load average before and after every round. The CLI is the interface both sides
share, so any two refs compare. The dataset is generated once by this checkout.

    .venv/bin/python benchmarks/cell_against.py --against ff7f23c --rounds 3
    .venv/bin/python benchmarks/cell_against.py --against main --method bc --episodes 3500
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def export(ref: str, where: Path) -> Path:
    """REF's src/ as a folder (git archive), for PYTHONPATH."""
    archive = where / "ref.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(archive), ref, "src"], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(where / "ref", filter="data")
    return where / "ref" / "src"


def train_seconds(src: Path, data: Path, out: Path, method: str, seed: int) -> float:
    """Wall seconds of `lga train` with the package in `src` (a fresh process)."""
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "lga.cli", "train", "--method", method, "--data", str(data),
           "--out", str(out), "--seed", str(seed), "--threads", "1", "--force", "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="git ref to compare with")
    p.add_argument("--method", default="lga")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        ref_src = export(args.against, tmp_path)
        data = tmp_path / "d.npz"
        subprocess.run([sys.executable, "-m", "lga.cli", "generate", "--episodes", str(args.episodes),
                        "--seed", str(1000 + args.seed), "--out", str(data), "--quiet"],
                       env={**os.environ, "PYTHONPATH": str(ROOT / "src")}, check=True,
                       stdout=subprocess.DEVNULL)
        sides = {"this checkout": ROOT / "src", args.against: ref_src}
        times: dict[str, list[float]] = {name: [] for name in sides}
        print(f"{args.method}, {args.episodes} demonstrations, seed {args.seed}; "
              f"load {os.getloadavg()[0]:.2f}")
        for r in range(args.rounds):
            order = list(sides) if r % 2 == 0 else list(sides)[::-1]
            for name in order:
                times[name].append(train_seconds(sides[name], data, tmp_path / f"run-{r}", args.method,
                                                 args.seed))
            print(f"round {r + 1}: " + "  ".join(f"{n} {times[n][-1]:.1f} s" for n in sides)
                  + f"  load {os.getloadavg()[0]:.2f}")
        med = {n: statistics.median(t) for n, t in times.items()}
        print("median: " + "  ".join(f"{n} {s:.1f} s" for n, s in med.items())
              + f"  ratio this / {args.against}: {med['this checkout'] / med[args.against]:.3f}")


if __name__ == "__main__":
    main()
