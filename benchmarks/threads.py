"""Thread policy: wall time of `lga train` (default settings) at each torch thread count.

Runs `lga train` as a subprocess per thread count, interleaved round by round so that a
change in the machine's load hits every contender alike, and prints the median wall time of
each, its ratio to the best, and the load average before and after. The default of
`--threads` (1, or OMP_NUM_THREADS) should be within 1.3x of the best on a busy machine.

    .venv/bin/python benchmarks/threads.py --episodes 500 --rounds 3 --threads 1,2
    .venv/bin/python benchmarks/threads.py --busy 2     # two spinning processes hold the cores
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def spin(stop: float) -> None:
    x = 0
    while time.time() < stop:
        x += 1


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", default="1,2")
    p.add_argument("--method", default="lga")
    p.add_argument("--busy", type=int, default=0, help="spinning processes to start beside (load)")
    args = p.parse_args()
    counts = [int(t) for t in args.threads.split(",")]
    lga = str(Path(sys.executable).with_name("lga"))
    tmp = Path(tempfile.mkdtemp(prefix="lga-threads-"))
    data = tmp / "d.npz"
    subprocess.run([lga, "generate", "--episodes", str(args.episodes), "--out", str(data), "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    spinners = [mp.Process(target=spin, args=(time.time() + 3600,)) for _ in range(args.busy)]
    for s in spinners:
        s.start()
    print(f"{os.cpu_count()} CPUs, {args.busy} spinning processes, load average before "
          f"{os.getloadavg()[0]:.2f}")
    times: dict[int, list[float]] = {t: [] for t in counts}
    try:
        for r in range(args.rounds):
            for t in (counts if r % 2 == 0 else counts[::-1]):
                env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
                t0 = time.perf_counter()
                subprocess.run([lga, "train", "--method", args.method, "--data", str(data), "--out",
                                str(tmp / f"run{t}"), "--force", "--quiet", "--threads", str(t)],
                               check=True, stdout=subprocess.DEVNULL, env=env)
                times[t].append(time.perf_counter() - t0)
    finally:
        for s in spinners:
            s.terminate()
    best = min(statistics.median(v) for v in times.values())
    print(f"load average after {os.getloadavg()[0]:.2f}")
    print(f"{'threads':>7s} {'median s':>9s} {'vs best':>8s}  all rounds")
    for t, v in times.items():
        m = statistics.median(v)
        print(f"{t:7d} {m:9.1f} {m / best:8.2f}  {', '.join(f'{x:.1f}' for x in v)}")


if __name__ == "__main__":
    main()
