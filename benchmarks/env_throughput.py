"""Environment throughput: env-steps per second of the batched NavEnv against mpe2 (and JaxMARL).

One env-step is one step of one episode in which every agent acts once, so one batched step of
B episodes counts as B env-steps. Measured, all in this one run on the same machine:

1. ``lga.env.NavEnv`` (N=3 agents, float32, CPU, torch's default thread count) at
   B = 1, 1024 and 16384 parallel episodes.
2. Farama ``mpe2.simple_spread_v3.parallel_env(N=3, continuous_actions=True, max_cycles=25)``,
   a single (B=1) PettingZoo parallel env: the baseline every ratio is taken against.
3. JaxMARL's ``MPE_simple_spread_v3`` (continuous actions) under ``jax.jit(jax.vmap(env.step))``
   at the same B values, only where ``import jaxmarl`` works (``pip install 'lga[jaxmarl]'``).

Every implementation runs whole 25-step episodes: reset, then 25 steps with random actions. The
reset is inside the timed region (a user pays for it too; JaxMARL resets automatically inside
``step`` when an episode ends). Random actions are drawn before timing, one pool of 25 steps per
implementation and batch size, reused by every episode. Each measurement is warmed up first (for
JAX that includes compilation, which is excluded), then the number of episodes per repeat is
calibrated to take about ``--target`` seconds, and the repeat is timed several times; the table
reports the MEDIAN over repeats (the best is printed too and every repeat goes to ``--json``).

The numbers are only as good as the machine is quiet: torch's intra-op threads wait for each
other at every batched kernel, so another busy process on a small machine can slow the torch
rows many times over (compare ``--threads 1``). The start's load average is printed and saved.

Run from the repository root::

    .venv/bin/python benchmarks/env_throughput.py            # about 1-2 minutes
    .venv/bin/python benchmarks/env_throughput.py --quick    # a few seconds per row
    .venv/bin/python benchmarks/env_throughput.py --json runs/env_throughput.json
    .venv/bin/python benchmarks/env_throughput.py --threads 1  # torch on one thread
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.env import NavEnv

N_AGENTS = 3
HORIZON = 25
BATCH_SIZES = (1, 1024, 16384)
OURS = "lga NavEnv (torch CPU)"
MPE2 = "mpe2 simple_spread_v3"
JAXMARL = "JaxMARL MPE_simple_spread_v3"

# run(n_episodes) plays n whole episodes (reset + HORIZON steps each) and returns when done.
EpisodeRunner = Callable[[int], None]


@dataclass
class Measurement:
    implementation: str
    batch_size: int
    episodes_per_repeat: int
    seconds: list[float] = field(default_factory=list)  # wall time of each timed repeat

    @property
    def env_steps_per_repeat(self) -> int:
        return self.episodes_per_repeat * HORIZON * self.batch_size

    @property
    def rates(self) -> list[float]:
        return [self.env_steps_per_repeat / s for s in self.seconds]

    @property
    def median(self) -> float:
        return statistics.median(self.rates)

    @property
    def best(self) -> float:
        return max(self.rates)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(env_steps_per_repeat=self.env_steps_per_repeat, env_steps_per_s=self.rates,
                 median_env_steps_per_s=self.median, best_env_steps_per_s=self.best)
        return d


def measure(name: str, batch_size: int, run: EpisodeRunner, target_s: float,
            repeats: int) -> Measurement:
    """Warm up, calibrate the episodes per repeat to about target_s seconds, then time repeats."""
    run(1)  # warm-up (allocator, caches, lazy initialisation)
    start = time.perf_counter()
    run(1)
    one = time.perf_counter() - start
    episodes = max(1, round(target_s / max(one, 1e-9)))
    m = Measurement(name, batch_size, episodes)
    if episodes == 1:  # the calibration run was a full (warm) repeat already
        m.seconds.append(one)
    while len(m.seconds) < repeats:
        start = time.perf_counter()
        run(episodes)
        m.seconds.append(time.perf_counter() - start)
    print(f"  {name:<30} B={batch_size:<6} {m.median:>14,.0f} env-steps/s "
          f"(best {m.best:,.0f}; {episodes} episodes x {repeats} repeats)", flush=True)
    return m


def replay(env: Any, actions: list[Any]) -> EpisodeRunner:
    """Whole episodes: reset, then the pre-drawn actions, one per step (for any env with reset/step)."""

    def run(n_episodes: int) -> None:
        for _ in range(n_episodes):
            env.reset()
            for a in actions:
                env.step(a)

    return run


def navenv_runner(batch_size: int, seed: int) -> EpisodeRunner:
    env = NavEnv(EnvConfig(n_agents=N_AGENTS, n_goals=N_AGENTS, horizon=HORIZON),
                 batch_size=batch_size, dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    actions = [torch.rand(batch_size, N_AGENTS, 2, generator=gen) * 2 - 1 for _ in range(HORIZON)]
    env.reset(seed=seed)
    return replay(env, actions)


def mpe2_runner(seed: int) -> EpisodeRunner:
    from mpe2 import simple_spread_v3

    env = simple_spread_v3.parallel_env(N=N_AGENTS, continuous_actions=True, max_cycles=HORIZON)
    env.reset(seed=seed)
    agents = list(env.agents)
    rng = np.random.default_rng(seed)
    actions = [{a: rng.random(5, dtype=np.float32) for a in agents} for _ in range(HORIZON)]
    return replay(env, actions)


def jaxmarl_runner(batch_size: int, seed: int) -> EpisodeRunner:
    import jax
    import jaxmarl
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT

    # JaxMARL's step_env sets done = (steps taken before this one) >= max_steps, so an episode
    # lasts max_steps + 1 calls of step; max_steps = HORIZON - 1 gives HORIZON-step episodes.
    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=N_AGENTS, num_landmarks=N_AGENTS,
                       action_type=CONTINUOUS_ACT, max_steps=HORIZON - 1)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    key = jax.random.PRNGKey(seed)
    key, k_reset, k_act, k_step = jax.random.split(key, 4)
    _, state = reset(jax.random.split(k_reset, batch_size))
    act_keys = jax.random.split(k_act, len(env.agents))
    actions = [
        {a: jax.random.uniform(jax.random.fold_in(k, t), (batch_size, 5))
         for a, k in zip(env.agents, act_keys, strict=True)}
        for t in range(HORIZON)
    ]
    keys = jax.random.split(k_step, HORIZON * batch_size)
    step_keys = list(keys.reshape(HORIZON, batch_size, *keys.shape[1:]))
    jax.block_until_ready((actions, step_keys))
    # Compile outside every timed region (measure()'s warm-up episode would include it).
    out = step(step_keys[0], state, actions[0])
    jax.block_until_ready(out)
    holder = [state]

    def run(n_episodes: int) -> None:
        # env.step resets an episode itself when it ends (after max_steps = HORIZON steps), so
        # HORIZON steps per episode include the reset, as for the other implementations.
        s = holder[0]
        for _ in range(n_episodes):
            for k, a in zip(step_keys, actions, strict=True):
                _, s, _, _, _ = step(k, s, a)
        jax.block_until_ready(s)
        holder[0] = s

    return run


def jaxmarl_available() -> bool:
    try:
        import jaxmarl  # noqa: F401
    except Exception:
        return False
    return True


def print_table(results: list[Measurement]) -> None:
    base = next(m.median for m in results if m.implementation == MPE2)
    jax_at = {m.batch_size: m.median for m in results if m.implementation == JAXMARL}
    header = f"{'implementation':<30} {'B':>6} {'env-steps/s':>14} {'vs mpe2':>9}"
    if jax_at:
        header += f" {'vs JaxMARL':>11}"
    print("\n" + header)
    print("-" * len(header))
    for m in results:
        line = (f"{m.implementation:<30} {m.batch_size:>6} {m.median:>14,.0f} "
                f"{m.median / base:>8.1f}x")
        if jax_at:
            vs = (f"{m.median / jax_at[m.batch_size]:>10.2f}x"
                  if m.implementation == OURS and m.batch_size in jax_at else f"{'':>11}")
            line += " " + vs
        print(line)
    print("(env-steps/s: median over repeats; ratios against the baseline measured in this run)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter repeats, fewer of them")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="write every measurement and the machine details to PATH")
    parser.add_argument("--target", type=float, default=None,
                        help="seconds per timed repeat (default 1.0, or 0.2 with --quick)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed repeats per row (default 5, or 3 with --quick)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's own default)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            parser.error("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    target = args.target if args.target is not None else (0.2 if args.quick else 1.0)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 5)
    if target <= 0 or repeats < 1:
        parser.error("--target must be > 0 and --repeats >= 1")

    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    meta: dict[str, Any] = {
        "python": sys.version.split()[0], "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "torch": torch.__version__, "torch_threads": threads,
        "numpy": np.__version__, "quick": args.quick, "target_s": target, "repeats": repeats,
        "n_agents": N_AGENTS, "horizon": HORIZON, "statistic": "median",
        "load_average_at_start": list(os.getloadavg()),
    }
    print(f"torch {torch.__version__}, {threads} torch threads, {os.cpu_count()} CPUs "
          f"(1-min load average {os.getloadavg()[0]:.2f}); N={N_AGENTS}, {HORIZON}-step "
          f"episodes, ~{target:g} s x {repeats} repeats per row")

    results: list[Measurement] = []
    for b in BATCH_SIZES:
        results.append(measure(OURS, b, navenv_runner(b, args.seed), target, repeats))
    results.append(measure(MPE2, 1, mpe2_runner(args.seed), target, repeats))
    if jaxmarl_available():
        import jax

        meta["jax"] = jax.__version__
        meta["jax_devices"] = [str(d) for d in jax.devices()]
        for b in BATCH_SIZES:
            results.append(measure(JAXMARL, b, jaxmarl_runner(b, args.seed), target, repeats))
    else:
        print("jaxmarl not installed (pip install 'lga[jaxmarl]')")

    print_table(results)
    print(f"total wall time {time.perf_counter() - t_start:.0f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"meta": meta, "results": [m.to_dict() for m in results]}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
