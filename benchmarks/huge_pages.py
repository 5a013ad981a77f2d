"""NavEnv.step's outputs from numpy's allocator (lga.env.fast.new_buffer) against torch.empty.

The numba backend allocates each step's outputs (positions, velocities, observation, reward,
contacts) with numpy: at small B that is cheaper than torch.empty, and from 4 MiB on numpy asks
Linux for transparent huge pages (madvise), where torch's allocator does not, so an observation
larger than glibc keeps for reuse (32 MiB) faults once per 4 KiB page as it is written. Each
case runs reset + 25 steps with `new_buffer` as it is and replaced by a torch.empty version, in
interleaved rounds (medians, one torch thread):

- N = 3, B = 1: where a step is mostly call overhead;
- N = --agents, B = --batch (20, 16 384: a 55 MB observation per step).

    .venv/bin/python benchmarks/huge_pages.py
    .venv/bin/python benchmarks/huge_pages.py --agents 10 --rounds 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

import lga.env.fast as fast
from lga.config import EnvConfig
from lga.env.navenv import NavEnv

NUMPY = fast.new_buffer
TORCH_DTYPE = {np.dtype(t): torch.from_numpy(np.empty(0, t)).dtype
               for t in (np.float32, np.float64, np.int64)}


def torch_buffer(shape: tuple[int, ...], dtype: np.dtype[Any]) -> tuple[torch.Tensor, np.ndarray]:
    """What new_buffer returns, from torch.empty."""
    t = torch.empty(shape, dtype=TORCH_DTYPE[dtype])
    return t, t.numpy()


def episodes(n: int, batch: int, count: int) -> Callable[[], None]:
    env = NavEnv(EnvConfig(n_agents=n, n_goals=n), batch_size=batch)
    actions = [torch.rand(batch, n, 2) * 2 - 1 for _ in range(env.config.horizon)]

    def run() -> None:
        for _ in range(count):
            env.reset(seed=0)
            for a in actions:
                env.step(a)
    return run


def timed(run: Callable[[], None], allocator: Any) -> float:
    fast.new_buffer = allocator
    try:
        start = time.perf_counter()
        run()
        return time.perf_counter() - start
    finally:
        fast.new_buffer = NUMPY


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--batch", type=int, default=16384)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    print(f"transparent huge pages: {thp.read_text().strip() if thp.exists() else 'unknown'}; "
          f"1-min load average {os.getloadavg()[0]:.2f}")
    cases = {"N = 3, B = 1, 400 episodes": episodes(3, 1, 400),
             f"N = {args.agents}, B = {args.batch}, 1 episode": episodes(args.agents, args.batch, 1)}
    kinds = {"numpy": NUMPY, "torch.empty": torch_buffer}
    seconds: dict[tuple[str, str], list[float]] = {(c, k): [] for c in cases for k in kinds}
    for case in cases.values():  # warm-up: compilation, the allocators' first pages
        for allocator in kinds.values():
            timed(case, allocator)
    for r in range(args.rounds):
        for c, case in cases.items():
            for k, allocator in kinds.items():
                seconds[c, k].append(timed(case, allocator))
        print(f"  round {r + 1}/{args.rounds} done, load average {os.getloadavg()[0]:.2f}", flush=True)
    for c in cases:
        mine, other = (statistics.median(seconds[c, k]) for k in kinds)
        print(f"{c:34s} numpy {mine:7.3f} s   torch.empty {other:7.3f} s   torch.empty / numpy "
              f"{other / mine:.2f}x")
    print(f"(medians of {args.rounds} interleaved rounds); load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
