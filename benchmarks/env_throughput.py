"""Environment throughput: env-steps per second of the batched NavEnv against the same code at a
git ref, mpe2, JaxMARL and a memory floor, all measured in one run.

One env-step is one step of one episode in which every agent acts once, so one batched step of
B episodes counts as B env-steps. For each number of agents N (``--agents``, default 3, 10, 20)
and batch size B, measured side by side:

1. ``lga.env.navenv.NavEnv`` (float32, CPU, its default backend), through ``step`` (reset + 25
   steps per episode, random actions drawn before timing), and the same steps with the resets
   untimed. At B = 1 also through the whole-episode entry point ``NavEnv.rollout_episode`` with
   a policy that replays the same pre-drawn actions ("rollout_episode").
2. The same rows on the source of git ref ``--against`` (default main), exported with
   ``git archive``. Each version runs in its own child process (benchmarks/env_worker.py) with
   its source first on PYTHONPATH, today's working tree included, so both run alike.
3. Farama ``mpe2.simple_spread_v3.parallel_env(N, continuous_actions=True, max_cycles=25)``,
   one PettingZoo parallel env (B = 1), with pre-drawn actions.
4. JaxMARL's ``MPE_simple_spread_v3`` (continuous) under ``jax.jit(jax.vmap(env.step))``, only
   where ``import jaxmarl`` works (a side venv; see benchmarks/README.md). It resets episodes
   itself inside ``step``, so it is timed per step; compilation is excluded. XLA runs on one
   thread unless ``--jax-default-threads``.
5. The memory floor of a step at (N, B): the least bytes one step must touch (read the state,
   the actions, the goals and the assignment; write the new state, the observation, the reward,
   the contact counts and the goals' copy), timed as a copy of that many bytes (half read, half
   written) in this run ("floor: copy"), and those bytes at the copy bandwidth of a 256 MB
   buffer, which no cache holds ("floor: DRAM"). NavEnv is timed against it per step, resets
   excluded ("NavEnv steps").

Every row is warmed up, then calibrated to about ``--target`` seconds per repeat; the rows are
measured in ``--rounds`` interleaved rounds (each round runs every row once, in the same order,
each version's row next to the other's) and the tables report MEDIANS over rounds, every ratio
taken between rows of this run. torch runs on one thread (``--threads``). The 1-minute load
average is printed at the start, after every round and at the end (all in ``--json``): a busy
machine slows every row, unevenly.

    .venv/bin/python benchmarks/env_throughput.py                  # several minutes
    .venv/bin/python benchmarks/env_throughput.py --quick --agents 3 --against none
    /tmp/jaxvenv/bin/python benchmarks/env_throughput.py --json runs/env_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from env_worker import HORIZON, Runner, episodes, timed

from lga.config import EnvConfig

OURS = "lga NavEnv"
OURS_EPISODE = "lga NavEnv.rollout_episode"
OURS_STEPS = "lga NavEnv steps (no reset)"
KINDS = {OURS: "episodes", OURS_EPISODE: "rollout", OURS_STEPS: "steps"}  # env_worker's kinds
MPE2 = "mpe2 simple_spread_v3"
JAXMARL = "JaxMARL MPE_simple_spread_v3"
FLOOR_COPY = "floor: copy of the bytes"
FLOOR_DRAM = "floor: bytes at DRAM bandwidth"

@dataclass
class Row:
    """One measured row of the table."""

    implementation: str  # OURS, OURS_EPISODE, OURS_STEPS for lga's rows
    n_agents: int
    batch_size: int
    env_steps_per_unit: int  # 0 for a floor row (its unit is one step's bytes)
    run: Runner = field(repr=False)
    units: int = 1
    seconds: list[float] = field(default_factory=list)  # one per round
    source: str = "today"  # lga's rows: "today" or the git ref they ran on

    @property
    def per_unit(self) -> float:
        """Median seconds per unit over the rounds."""
        return statistics.median(self.seconds) / self.units

    @property
    def rate(self) -> float:
        return self.env_steps_per_unit / self.per_unit

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k != "run"}
        d["median_seconds_per_unit"] = self.per_unit
        if self.env_steps_per_unit:
            d["median_env_steps_per_s"] = self.rate
        return d


def mpe2_runner(n: int, seed: int) -> Runner:
    try:  # mpe2 1.1.1; 1.2.0 ships simple_spread_v4 only, the same at its defaults
        from mpe2 import simple_spread_v3 as spread
    except ImportError:
        from mpe2 import simple_spread_v4 as spread

    env = spread.parallel_env(N=n, continuous_actions=True, max_cycles=HORIZON)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = [{a: rng.random(5, dtype=np.float32) for a in env.agents} for _ in range(HORIZON)]
    return episodes(env, actions)  # type: ignore[arg-type]


def jaxmarl_runner(n: int, batch: int, seed: int) -> Runner:
    import jax
    import jaxmarl
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT

    # JaxMARL ends an episode when the steps taken before this one reach max_steps, so an
    # episode lasts max_steps + 1 calls of step: max_steps = HORIZON - 1 gives HORIZON steps.
    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=n, num_landmarks=n,
                       action_type=CONTINUOUS_ACT, max_steps=HORIZON - 1)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    key = jax.random.PRNGKey(seed)
    key, k_reset, k_act, k_step = jax.random.split(key, 4)
    _, state = reset(jax.random.split(k_reset, batch))
    act_keys = jax.random.split(k_act, len(env.agents))
    actions = [{a: jax.random.uniform(jax.random.fold_in(k, t), (batch, 5))
                for a, k in zip(env.agents, act_keys, strict=True)} for t in range(HORIZON)]
    keys = jax.random.split(k_step, HORIZON * batch)
    step_keys = list(keys.reshape(HORIZON, batch, *keys.shape[1:]))
    jax.block_until_ready((actions, step_keys))
    jax.block_until_ready(step(step_keys[0], state, actions[0]))  # compile outside the timing
    holder = [state, 0]

    def body(units: int) -> None:
        s, t = holder
        for _ in range(units):
            _, s, _, _, _ = step(step_keys[t], s, actions[t])
            t = (t + 1) % HORIZON
        jax.block_until_ready(s)
        holder[0], holder[1] = s, t
    return timed(body)


def step_bytes(n: int, batch: int, itemsize: int = 4) -> int:
    """The least bytes one step touches at N = K agents: read pos, vel, action [B, N, 2],
    goals [B, K, 2] and the assignment [B, N] (int64); write pos, vel, the observation
    [B, N, D], the reward [B, N], the contact counts [B, N] (int64) and the goals' copy.
    """
    d = EnvConfig(n_agents=n, n_goals=n).obs_dim
    xy = batch * n * 2 * itemsize
    read = 3 * xy + xy + batch * n * 8
    write = 2 * xy + batch * n * d * itemsize + batch * n * itemsize + batch * n * 8 + xy
    return read + write


def copy_runner(nbytes: int) -> Runner:
    """Copies of nbytes / 2 bytes (so nbytes are touched: half read, half written)."""
    src = torch.rand(max(nbytes // 8, 1))
    dst = torch.empty_like(src)

    def body(units: int) -> None:
        for _ in range(units):
            dst.copy_(src)
    return timed(body)


def dram_bandwidth(repeats: int = 5) -> float:
    """Bytes per second touched by a copy of 256 MB (read + written), median of repeats."""
    n = 2 ** 28 // 4
    src, dst = torch.rand(n), torch.empty(n)
    dst.copy_(src)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        dst.copy_(src)
        times.append(time.perf_counter() - start)
    return 2 * n * 4 / statistics.median(times)


def jaxmarl_available() -> bool:
    try:
        import jaxmarl  # noqa: F401
    except Exception:
        return False
    return True


class Worker:
    """A child process (env_worker.py) running lga's rows on one version's source."""

    def __init__(self, src: Path, threads: int) -> None:
        env = {**os.environ, "PYTHONPATH": str(src)}
        script = Path(__file__).resolve().parent / "env_worker.py"
        self.process = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True, env=env)
        self.threads = threads

    def ask(self, request: dict[str, Any]) -> dict[str, Any]:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"env_worker.py exited with {self.process.wait()}")
        answer: dict[str, Any] = json.loads(line)
        return answer

    def runner(self, implementation: str, n: int, batch: int, seed: int) -> Runner:
        index = self.ask({"build": [KINDS[implementation], n, batch, seed, self.threads]})["row"]
        return lambda units: float(self.ask({"run": index, "units": units})["seconds"])

    def close(self) -> None:
        if self.process.stdin is not None:
            self.process.stdin.close()
        self.process.wait()


def exported_source(ref: str) -> Path | None:
    """The src folder of git ref `ref` of this repository, exported with git archive into a
    temporary folder; None where git or the ref is missing (an sdist, a shallow clone).
    """
    repo = Path(__file__).resolve().parent.parent
    archive = subprocess.run(["git", "-C", str(repo), "archive", ref, "src"], capture_output=True)
    if archive.returncode != 0:
        return None
    out = Path(tempfile.mkdtemp(prefix=f"env-throughput-{ref.replace('/', '_')}-"))
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    return out / "src"


def build_rows(agents: list[int], batches: dict[int, list[int]], seed: int, with_jax: bool,
               workers: dict[str, Worker]) -> list[Row]:
    """Every row, in the order of a round; each lga row once per version (workers), adjacent."""
    rows: list[Row] = []

    def ours(implementation: str, n: int, b: int, per_unit: int) -> None:
        for source, worker in workers.items():
            rows.append(Row(implementation, n, b, per_unit, worker.runner(implementation, n, b, seed),
                            source=source))

    for n in agents:
        rows.append(Row(MPE2, n, 1, HORIZON, mpe2_runner(n, seed)))
        for b in batches[n]:
            ours(OURS, n, b, HORIZON * b)
            ours(OURS_EPISODE if b == 1 else OURS_STEPS, n, b, HORIZON if b == 1 else HORIZON * b)
            if with_jax:
                rows.append(Row(JAXMARL, n, b, b, jaxmarl_runner(n, b, seed)))
            if b > 1:
                rows.append(Row(FLOOR_COPY, n, b, 0, copy_runner(step_bytes(n, b))))
    return rows


def calibrate(row: Row, target: float) -> None:
    row.run(1)  # warm-up: allocator, caches, compiled kernels
    one = row.run(1)
    row.units = max(1, round(target / max(one, 1e-9)))


def fmt_rate(x: float) -> str:
    return f"{x:>14,.0f}"


def report(rows: list[Row], dram_bw: float, against: str | None) -> dict[str, Any]:
    """Print the tables; return the ratios (today's lga rows against mpe2, JaxMARL and `against`)."""
    ratios: dict[str, Any] = {}
    for n in sorted({r.n_agents for r in rows}):
        mine = [r for r in rows if r.n_agents == n]
        mpe2 = next((r.rate for r in mine if r.implementation == MPE2), None)
        jax_at = {r.batch_size: r.rate for r in mine if r.implementation == JAXMARL}
        ref_at = {(r.implementation, r.batch_size): r.rate for r in mine if r.source == against}
        header = (f"{'N=' + str(n):<6}{'implementation':<40} {'B':>6} {'env-steps/s':>14} "
                  f"{'vs mpe2':>9} {'vs JaxMARL':>11} {'vs ' + (against or '-'):>12}")
        print("\n" + header + "\n" + "-" * len(header))
        for r in mine:
            if not r.env_steps_per_unit:
                continue
            today = r.implementation in KINDS and r.source == "today"
            vs_jax = r.rate / jax_at[r.batch_size] if today and r.batch_size in jax_at else None
            vs_ref = r.rate / ref_at[r.implementation, r.batch_size] if today and against else None
            vs_mpe2 = r.rate / mpe2 if mpe2 else None
            name = r.implementation if r.source == "today" else f"{r.implementation} ({r.source})"
            cells = [f"{v:>{w - 1}.{d}f}x" if v is not None else " " * w
                     for v, w, d in ((vs_mpe2, 9, 1), (vs_jax, 11, 1), (vs_ref, 12, 3))]
            print(f"{'':<6}{name:<40} {r.batch_size:>6} {fmt_rate(r.rate)} {' '.join(cells)}")
            if r.source == "today":
                ratios[f"N={n},B={r.batch_size},{r.implementation}"] = {
                    "env_steps_per_s": r.rate, "vs_mpe2": vs_mpe2, "vs_jaxmarl": vs_jax,
                    f"vs_{against}": vs_ref}
        for b in sorted({r.batch_size for r in mine if r.implementation == FLOOR_COPY}):
            at_b = {r.implementation: r.per_unit for r in mine if r.batch_size == b and r.source == "today"}
            step_t, copy_t = at_b[OURS_STEPS] / HORIZON, at_b[FLOOR_COPY]
            nbytes = step_bytes(n, b)
            dram_t = nbytes / dram_bw
            print(f"{'':<6}memory floor at B={b}: a step touches >= {nbytes / 1e6:.2f} MB; NavEnv step "
                  f"{step_t * 1e6:,.0f} us = {step_t / copy_t:.1f}x a copy of those bytes "
                  f"({copy_t * 1e6:,.0f} us), {step_t / dram_t:.1f}x them at DRAM bandwidth "
                  f"({dram_t * 1e6:,.0f} us at {dram_bw / 1e9:.1f} GB/s)")
            ratios[f"N={n},B={b},floor"] = {"bytes": nbytes, "step_s": step_t, "copy_s": copy_t,
                                            "dram_s": dram_t, "step_over_copy": step_t / copy_t,
                                            "step_over_dram": step_t / dram_t}
    print("(medians over interleaved rounds; every ratio between rows of this run)")
    return ratios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter repeats, 3 rounds")
    parser.add_argument("--agents", default="3,10,20", help="comma-separated N values")
    parser.add_argument("--batch-sizes", default=None,
                        help="comma-separated B values for every N (default: 1,1024,16384 for "
                             "N = 3 and 1024,16384 otherwise)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH")
    parser.add_argument("--target", type=float, default=None, help="seconds per repeat (0.5; 0.2 quick)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds (5; 3 quick)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--against", default="main", metavar="REF",
                        help="also run lga's rows on git ref REF's source (default main; none: skip)")
    parser.add_argument("--no-jax", action="store_true", help="skip JaxMARL even if installed")
    parser.add_argument("--jax-default-threads", action="store_true",
                        help="let XLA use its default thread pool (default: one thread)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not args.jax_default_threads:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1").strip()
    torch.set_num_threads(args.threads)
    target = args.target if args.target is not None else (0.2 if args.quick else 0.5)
    rounds = args.rounds if args.rounds is not None else (3 if args.quick else 5)
    agents = [int(a) for a in args.agents.split(",")]
    if args.batch_sizes:
        batches = {n: [int(b) for b in args.batch_sizes.split(",")] for n in agents}
    else:
        batches = {n: [1, 1024, 16384] if n <= 3 else [1024, 16384] for n in agents}
    with_jax = not args.no_jax and jaxmarl_available()
    against = None if args.against == "none" else args.against
    sources = {"today": Path(__file__).resolve().parent.parent / "src"}
    if against is not None:
        exported = exported_source(against)
        if exported is None:
            print(f"note: git ref {against} not found here; only today's code runs")
            against = None
        else:
            sources[against] = exported
    workers = {name: Worker(src, args.threads) for name, src in sources.items()}

    loads = [os.getloadavg()[0]]
    start = time.perf_counter()
    print(f"torch {torch.__version__} on {torch.get_num_threads()} thread(s), {os.cpu_count()} CPUs, "
          f"1-min load average {loads[0]:.2f}; {HORIZON}-step episodes; ~{target:g} s per repeat, "
          f"{rounds} interleaved rounds" + ("" if with_jax else "; JaxMARL not installed")
          + (f"; against git ref {against}" if against else ""))
    rows = build_rows(agents, batches, args.seed, with_jax, workers)
    for row in rows:
        calibrate(row, target)
    dram_bw = dram_bandwidth()
    for k in range(rounds):
        for row in rows:
            row.seconds.append(row.run(row.units))
        loads.append(os.getloadavg()[0])
        print(f"  round {k + 1}/{rounds} done, load average {loads[-1]:.2f}", flush=True)
    ratios = report(rows, dram_bw, against)
    for worker in workers.values():
        worker.close()
    loads.append(os.getloadavg()[0])
    print(f"total wall time {time.perf_counter() - start:.0f} s; load average at the end {loads[-1]:.2f}")
    if args.json is not None:
        meta: dict[str, Any] = {
            "python": sys.version.split()[0], "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "numpy": np.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "rounds": rounds,
            "target_s": target, "horizon": HORIZON, "statistic": "median over rounds",
            "load_average_1min": loads, "dram_copy_bandwidth_bytes_per_s": dram_bw,
            "against": against,
        }
        if with_jax:
            import jax

            meta.update(jax=jax.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""))
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "rows": [r.to_dict() for r in rows],
                                         "ratios": ratios}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
