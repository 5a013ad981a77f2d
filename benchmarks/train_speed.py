r"""Training cost: E-step and M-step time per EM iteration against the previous implementation
and a matmul rate, and time per iteration and peak memory against N, all in one run.

For each number of agents N (``--agents``, default 3, 10, 20; N > 3 in the scaled arena,
``lga.env.arenas.scaled_env_config``) on ``--episodes`` expert demonstrations (500), measured side by side
in ``--rounds`` interleaved rounds (medians reported, every ratio between rows of this run):

1. **E-step decoder**: ``lga.methods.base.log_likelihood`` (split first layer, fused bias and
   ReLU; with the default candidate pruning where K exceeds it) against the previous one
   (``benchmarks/decoder_previous.py``: the [.., N, K, D+2] inputs through nn.Sequential and
   torch.distributions) on the same weights, and against a **matmul** of the decoder's hidden
   layer, [R, h] @ [h, h] for the same R = T N K rows in chunks of the same size: the one GEMM
   no implementation can avoid, so "vs matmul" is the share of that rate the whole E-step reaches.
2. **M-step**: ``lga.m_step.m_step`` (the default 200 Adam updates of 512 rows) with today's
   decoder against the same loop on the previous decoder's forward (``PreviousDecoder``), each on
   its own copy of the same weights.
3. **posterior**: the default preset's E-step posterior on those log-likelihoods (lga's chain:
   exact, segments or one reset, ``lga.methods.chain.chain_route``).

``--memory`` then runs, for each N (``--rounds 0``: only this), one subprocess that loads the
dataset file and trains the default lga for ``--iterations`` EM iterations, and reports its peak
resident memory (VmHWM of /proc/self/status, the whole process: torch alone is ~270 MB; not
ru_maxrss, which Linux carries over exec from the forking parent), the
peak of numpy's allocations (tracemalloc) and the seconds per EM iteration in the E-step
(``assign``) and the M-step; with ``--against REF`` (e.g. main) the same subprocess again on git
ref REF's source (exported with ``git archive``, on PYTHONPATH) and the ratios REF / today. The
1-minute load average is printed at the start, after every round and at the end.

    .venv/bin/python benchmarks/train_speed.py --agents 3 --rounds 3
    .venv/bin/python benchmarks/train_speed.py --agents 3,10,20 --memory
    .venv/bin/python benchmarks/train_speed.py --agents 10,20,50 --rounds 0 --memory --against main \
        --memory-episodes 500,500,50     # peak memory and s/iteration against main's code
    .venv/bin/python benchmarks/train_speed.py --coverage --agents 10,20,50   # pruning's reach
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import decoder_previous  # noqa: E402

from lga.config import EnvConfig, preset_config  # noqa: E402
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations  # noqa: E402
from lga.env.arenas import scaled_env_config  # noqa: E402
from lga.m_step import m_step
from lga.methods.base import SCORE_ROWS, TrainingData, log_likelihood, uniform_weights  # noqa: E402
from lga.methods.chain import chain_route
from lga.methods.lga import chain_e_step, e_step, uniform_log_prior  # noqa: E402
from lga.models import GaussianPolicy  # noqa: E402


class PreviousDecoder(GaussianPolicy):
    """Today's weights with the forward of commit a455027 (nn.Sequential, torch.distributions)."""

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return decoder_previous._log_prob(self, x, action)

    def mean_action(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[..., :2]


def env_for(n: int) -> EnvConfig:
    return EnvConfig() if n <= 3 else scaled_env_config(n)


def dataset(n: int, episodes: int, folder: Path) -> Path:
    path = folder / f"n{n}-m{episodes}.npz"
    if not path.is_file():
        generate_demonstrations(episodes, seed=1000, env_config=env_for(n)).save(path)
    return path


def timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def matmul_runner(rows: int, hidden: int) -> Callable[[], Any]:
    """The hidden layer's GEMM for `rows` rows, in chunks of SCORE_ROWS."""
    w = torch.randn(hidden, hidden)
    x = torch.randn(SCORE_ROWS, hidden)

    def run() -> None:
        for s in range(0, rows, SCORE_ROWS):
            torch.mm(x[: min(SCORE_ROWS, rows - s)], w)
    return run


def measure(ns: list[int], episodes: int, rounds: int, folder: Path) -> None:
    cfg = preset_config("lga")
    rows: dict[tuple[int, str], list[float]] = {}
    setups: dict[int, dict[str, Any]] = {}
    for n in ns:
        demos = Demonstrations.load(dataset(n, episodes, folder))
        full = TrainingData.from_demonstrations(demos)
        pruned = TrainingData.from_demonstrations(demos, candidates=cfg.candidate_count(demos.n_goals))
        torch.manual_seed(0)
        model = GaussianPolicy(full.in_dim, cfg.model)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        m_step(model, opt, uniform_weights(full), full, "nll", cfg, torch.Generator().manual_seed(0))
        previous = PreviousDecoder(full.in_dim, cfg.model)
        previous.load_state_dict(model.state_dict())
        t, nn_, k = full.shape
        setups[n] = dict(model=model, previous=previous, full=full, pruned=pruned, t=t, k=k,
                         log_lik=log_likelihood(model, pruned), horizon=demos.horizon,
                         m_models={"today": copy.deepcopy(model), "previous": copy.deepcopy(previous)})
        for mdl in setups[n]["m_models"].values():
            mdl.opt = torch.optim.Adam(mdl.parameters(), lr=cfg.lr)  # type: ignore[assignment]
        setups[n]["weights"] = uniform_weights(full)
        print(f"N={n}: T={t} steps, K={k}, {t * n * k:,} (step, agent, goal) rows; candidates "
              f"{'all' if pruned.candidates is None else pruned.candidates.shape[-1]}; chain route "
              f"{chain_route(demos.horizon, n, k)}", flush=True)

    def contenders(n: int) -> dict[str, Callable[[], Any]]:
        s = setups[n]
        full, pruned, model, previous = s["full"], s["pruned"], s["model"], s["previous"]
        out: dict[str, Callable[[], Any]] = {
            "E-step previous": lambda: decoder_previous.log_likelihood(previous, full.obs, full.goals,
                                                                       full.actions),
            "E-step today, all goals": lambda: log_likelihood(model, full),
            "matmul, same rows": matmul_runner(s["t"] * n * s["k"], cfg.model.hidden),
        }
        if pruned.candidates is not None:
            out["E-step today, pruned"] = lambda: log_likelihood(model, pruned)
        for name, mdl in s["m_models"].items():
            out[f"M-step {name}"] = (lambda mdl=mdl: m_step(mdl, mdl.opt, s["weights"], full, "nll", cfg,
                                                            torch.Generator().manual_seed(1)))
        out["posterior"] = lambda: _posterior(cfg, s["log_lik"], s["horizon"])
        return out

    for r in range(rounds):
        for n in ns:
            for name, fn in contenders(n).items():
                rows.setdefault((n, name), []).append(timed(fn))
        print(f"  round {r + 1}/{rounds} done, load average {os.getloadavg()[0]:.2f}", flush=True)

    print(f"\n{'N':>3} {'row':28s} {'median s':>9s}  {'vs previous':>11s}  {'vs matmul':>9s}  rounds")
    for n in ns:
        med = {name: statistics.median(v) for (m, name), v in rows.items() if m == n}
        for name, sec in med.items():
            ratio = ""
            if name.startswith("E-step today"):
                ratio = f"{med['E-step previous'] / sec:10.2f}x"
            elif name == "M-step today":
                ratio = f"{med['M-step previous'] / sec:10.2f}x"
            same_rows = name.startswith("E-step") and "pruned" not in name
            vs_mm = f"{med['matmul, same rows'] / sec:8.2f}x" if same_rows else ""
            print(f"{n:3d} {name:28s} {sec:9.3f}  {ratio:>11s}  {vs_mm:>9s}  "
                  + ", ".join(f"{x:.3f}" for x in rows[(n, name)]))


def _posterior(cfg: Any, log_lik: torch.Tensor, horizon: int) -> Any:
    """The default posterior of lga on log_lik [T, N, K] (the chain at a switch rate of 1e-3)."""
    if cfg.posterior == "chain":
        return chain_e_step(log_lik, horizon, 1e-3)
    return e_step(log_lik, uniform_log_prior(log_lik.shape[-1]), horizon, cfg.posterior,
                  cfg.one_goal_per_agent)


CHILD = r"""
import json, resource, sys, time, tracemalloc
import torch
torch.set_num_threads(1)
tracemalloc.start()
from lga.config import preset_config
from lga.data.dataset import Demonstrations
import lga.trainer as T
demos = Demonstrations.load(sys.argv[1])
cfg = preset_config("lga", iterations=int(sys.argv[2]), max_iterations=None)
times = {"e": [], "m": []}
orig_m = T.m_step
def m_step(*a, **k):
    t0 = time.perf_counter(); out = orig_m(*a, **k); times["m"].append(time.perf_counter() - t0); return out
T.m_step = m_step
from lga.methods import make_method
method = make_method(cfg, demos)
orig_assign = method.assign
def assign(*a, **k):
    t0 = time.perf_counter(); out = orig_assign(*a, **k)
    times["e"].append(time.perf_counter() - t0); return out
method.assign = assign
T.train(demos, cfg, method=method)
def peak_rss_mb():
    # VmHWM: this process's own high-water mark. ru_maxrss is not: Linux carries it over exec
    # from the forking parent (here the benchmark, which may have generated a large dataset).
    try:
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmHWM")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"maxrss_mb": peak_rss_mb(),
                  "numpy_peak_mb": tracemalloc.get_traced_memory()[1] / 2**20,
                  "e_step_s": times["e"][1:], "m_step_s": times["m"]}))
"""


def source_of(ref: str, folder: Path) -> Path:
    """The package source of git ref `ref` of this repository, exported under folder (for
    PYTHONPATH): the baseline a --memory row is measured against.
    """
    out = folder / f"src-{ref.replace('/', '_')}"
    if not out.is_dir():
        out.mkdir(parents=True)
        repo = Path(__file__).resolve().parent.parent
        archive = subprocess.run(["git", "-C", str(repo), "archive", ref, "src"], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out / "src"


def _child(path: Path, iterations: int, src: Path | None) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if src is not None:
        env["PYTHONPATH"] = str(src)
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), str(iterations)], capture_output=True,
                         text=True, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def memory(ns: list[int], episodes: list[int], iterations: int, folder: Path, against: str | None) -> None:
    print(f"\nper N: one subprocess, default lga for {iterations} EM iterations (E-step: the iterations "
          "after the first, whose weights are uniform)" + (f"; then the same on git ref {against}, "
                                                           "whose source is exported" if against else ""))
    print(f"{'N':>3} {'M':>5} {'code':8s} {'T N K rows':>12s} {'E-step s/it':>11s} {'M-step s/it':>11s} "
          f"{'peak RSS MB':>11s} {'numpy peak MB':>13s}  load")
    codes: list[tuple[str, Path | None]] = [("today", None)]
    if against:
        codes.append((against, source_of(against, folder)))
    for n, m in zip(ns, episodes, strict=True):
        path = dataset(n, m, folder)
        t = m * env_for(n).horizon
        res = {}
        for name, src in codes:
            res[name] = r = _child(path, iterations, src)
            print(f"{n:3d} {m:5d} {name:8s} {t * n * n:12,d} {statistics.median(r['e_step_s']):11.2f} "
                  f"{statistics.median(r['m_step_s']):11.2f} {r['maxrss_mb']:11.0f} "
                  f"{r['numpy_peak_mb']:13.0f}  {os.getloadavg()[0]:.2f}", flush=True)
        if against:
            a, b = res["today"], res[against]
            print(f"{'':3s} {'':5s} {'ratio':8s} {'(' + against + ' / today)':>12s} "
                  f"{statistics.median(b['e_step_s']) / statistics.median(a['e_step_s']):10.2f}x "
                  f"{statistics.median(b['m_step_s']) / statistics.median(a['m_step_s']):10.2f}x "
                  f"{b['maxrss_mb'] / a['maxrss_mb']:10.2f}x "
                  f"{b['numpy_peak_mb'] / a['numpy_peak_mb']:12.2f}x",
                  flush=True)


def coverage_table(ns: list[int], episodes: int) -> None:
    from lga.config import scenario_config
    from lga.methods.candidates import coverage

    print("\nshare of agent-steps whose hidden goal is among the C candidates (measurement only)")
    cases = [(f"static N={n}", env_for(n)) for n in ns]
    cases += [("relay N=3 (K=6)", scenario_config("relay")), ("swap N=3", scenario_config("swap")),
              ("moving N=3", scenario_config("moving"))]
    for name, env in cases:
        demos = generate_demonstrations(episodes, seed=1000, env_config=env)
        data = TrainingData.from_demonstrations(demos, candidates=max(env.n_goals - 1, 1))
        z = torch.from_numpy(demos.hidden_assignments)
        cand = data.candidates
        assert cand is not None
        shown = {c: coverage(cand[..., :c], z) for c in (1, 2, 3, 4, 6, 8) if c < env.n_goals}
        print(f"  {name:18s} " + "  ".join(f"C={c}: {v:.4f}" for c, v in shown.items()), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", default="3,10,20")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--memory", action="store_true", help="also peak memory and time per iteration vs N")
    p.add_argument("--iterations", type=int, default=3, help="EM iterations per --memory run")
    p.add_argument("--memory-episodes", default=None,
                   help="--memory: demonstrations per N (a comma list, one per --agents; default --episodes)")
    p.add_argument("--against", default=None, metavar="REF",
                   help="--memory: also run git ref REF's code (e.g. main) on the same data")
    p.add_argument("--coverage", action="store_true", help="only the candidates' coverage of the labels")
    p.add_argument("--data-dir", type=Path, default=None, help="keep generated datasets here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ns = [int(v) for v in args.agents.split(",")]
    print(f"torch {torch.__version__} on 1 thread, {os.cpu_count()} CPUs, 1-min load average "
          f"{os.getloadavg()[0]:.2f}; {args.episodes} demonstrations per N", flush=True)
    if args.coverage:
        coverage_table(ns, min(args.episodes, 200))
        return 0
    folder = args.data_dir or Path(tempfile.mkdtemp(prefix="lga-train-speed-"))
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.rounds > 0:
        measure(ns, args.episodes, args.rounds, folder)
    if args.memory:
        per_n = ([int(v) for v in args.memory_episodes.split(",")] if args.memory_episodes
                 else [args.episodes] * len(ns))
        memory(ns, per_n, args.iterations, folder, args.against)
    print(f"(medians over interleaved rounds; ratios between rows of this run)\ntotal "
          f"{time.perf_counter() - t0:.0f} s, load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
