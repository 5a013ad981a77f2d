"""The temporal posterior's cost and accuracy: lga.methods.chain against today's E-step.

Timing (default): for N = K agents and goals, on the same planted log-likelihoods
[M, H, N, K] (goals redrawn with probability 0.05 per step, the planted goal 2 nats above the
rest, noise sd 1), the median over interleaved rounds of

* ``e_step``: today's episode-tied one-goal-per-agent E-step (lga.methods.lga; exact over the
  maps up to 5040 of them, Sinkhorn beyond), the baseline every ratio is taken against;
* ``chain``: ``chain_posterior`` (exact forward-backward up to EXACT_CHAIN_MAPS maps, the
  segment route beyond), and where both routes are worth timing (N = K in 6..8) each route
  forced, which is where the switch point comes from;
* ``viterbi``: ``chain_viterbi`` against hard-EM's per-step Hungarian (``hard_assignment``).

``--agreement`` instead measures the segment route against the exact chain on small N
(planted switches, several separations and seeds): max and mean |lambda difference|, argmax
agreement, accuracy against the planted maps, the log-evidence gap per episode and the
expected switches; and whether the two Viterbi routes return the same paths.

Everything runs on one torch thread; the load average at the start is printed. Run from the
repository root::

    .venv/bin/python benchmarks/estep_chain.py                 # a few minutes
    .venv/bin/python benchmarks/estep_chain.py --quick         # smaller M, 1 round
    .venv/bin/python benchmarks/estep_chain.py --episodes 20   # cost against N at one M
    .venv/bin/python benchmarks/estep_chain.py --agreement
    .venv/bin/python benchmarks/estep_chain.py --json runs/estep_chain.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga.methods.chain import EXACT_CHAIN_MAPS, chain_posterior, chain_viterbi
from lga.methods.hard_em import hard_assignment
from lga.methods.lga import e_step, injective_maps

HORIZON = 25
EPS = 0.05
# N = K -> episodes M: 500 where one call stays within seconds, fewer where it would take minutes
SIZES = {3: 500, 5: 500, 6: 500, 7: 500, 8: 100, 10: 100, 20: 40, 50: 20}
ROUTE_SIZES = (6, 7, 8)  # both routes are timed here: the switch point


def planted_switching(m: int, h: int, n: int, eps: float, sep: float, seed: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Permutations [M, H, N] redrawn with probability eps per step, and log_lik [M, H, N, N]."""
    rng = np.random.default_rng(seed)
    paths = np.empty((m, h, n), dtype=np.int64)
    paths[:, 0] = rng.permuted(np.tile(np.arange(n), (m, 1)), axis=1)
    for t in range(1, h):
        fresh = rng.permuted(np.tile(np.arange(n), (m, 1)), axis=1)
        paths[:, t] = np.where((rng.random(m) < eps)[:, None], fresh, paths[:, t - 1])
    onehot = torch.nn.functional.one_hot(torch.from_numpy(paths), n).double()
    gen = torch.Generator().manual_seed(seed + 1)
    return torch.from_numpy(paths), sep * onehot + torch.randn(onehot.shape, generator=gen,
                                                               dtype=torch.float64)


def simulate_chain(m: int, h: int, n: int, k: int, eps: float, seed: int) -> torch.Tensor:
    """Paths of maps [M, H, N] from the chain's own stay-or-jump prior."""
    rng = np.random.default_rng(seed)
    maps = injective_maps(n, k).numpy()
    p = len(maps)
    state = np.empty((m, h), dtype=np.int64)
    state[:, 0] = rng.integers(p, size=m)
    for t in range(1, h):
        other = (state[:, t - 1] + 1 + rng.integers(p - 1, size=m)) % p
        state[:, t] = np.where(rng.random(m) < eps, other, state[:, t - 1])
    return torch.from_numpy(maps[state])


def timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def timing(rounds: int, quick: bool, episodes: int | None) -> list[dict[str, Any]]:
    rows = []
    for n, m in SIZES.items():
        m = episodes or (max(2, m // 10) if quick else m)
        _, log_lik = planted_switching(m, HORIZON, n, EPS, 2.0, seed=n)
        flat = log_lik.reshape(m * HORIZON, n, n).float()  # the trainer's [T, N, K] float32
        log_theta = torch.full((n,), -math.log(n))
        candidates: dict[str, Callable[[], Any]] = {
            "e_step": partial(e_step, flat, log_theta, HORIZON, "episode", True),
            "chain": partial(chain_posterior, log_lik, EPS),
            "hungarian": partial(hard_assignment, flat),
            "viterbi": partial(chain_viterbi, log_lik, EPS),
        }
        if n in ROUTE_SIZES:
            candidates["chain exact"] = partial(chain_posterior, log_lik, EPS, max_exact_maps=10**9)
            candidates["chain segment"] = partial(chain_posterior, log_lik, EPS, max_exact_maps=0)
        seconds: dict[str, list[float]] = {name: [] for name in candidates}
        for fn in candidates.values():
            fn()  # warm-up
        for _ in range(rounds):  # interleaved: every method once per round
            for name, fn in candidates.items():
                seconds[name].append(timed(fn))
        median = {name: statistics.median(s) for name, s in seconds.items()}
        route = "exact" if math.perm(n, n) <= EXACT_CHAIN_MAPS else "segment"
        row = dict(n=n, k=n, m=m, h=HORIZON, route=route, median_s=median, seconds=seconds)
        rows.append(row)
        extra = ""
        if n in ROUTE_SIZES:
            extra = (f"  exact {median['chain exact']:8.3f}s  segment {median['chain segment']:8.3f}s"
                     f"  exact/segment {median['chain exact'] / median['chain segment']:6.2f}")
        print(f"N=K={n:3d} M={m:4d} {route:7s}  e_step {median['e_step']:8.3f}s  chain "
              f"{median['chain']:8.3f}s  chain/e_step {median['chain'] / median['e_step']:8.1f}  |  "
              f"hungarian {median['hungarian']:7.3f}s  viterbi {median['viterbi']:7.3f}s{extra}",
              flush=True)
    return rows


def agreement(seeds: int) -> list[dict[str, Any]]:
    rows = []
    m = 20
    for n, k in [(3, 3), (3, 4), (4, 4), (4, 5), (5, 5), (6, 6)]:
        for sep in (4.0, 2.0, 1.0):
            stats: dict[str, list[float]] = {}
            for seed in range(seeds):
                paths = simulate_chain(m, HORIZON, n, k, EPS, seed)
                gen = torch.Generator().manual_seed(seed + 100)
                onehot = torch.nn.functional.one_hot(paths, k).double()
                log_lik = sep * onehot + torch.randn(onehot.shape, generator=gen,
                                                     dtype=torch.float64)
                exact = chain_posterior(log_lik, EPS, max_exact_maps=10**9)
                approx = chain_posterior(log_lik, EPS, max_exact_maps=0)
                diff = (exact.lam - approx.lam).abs()
                same_path = torch.equal(chain_viterbi(log_lik, EPS, max_exact_maps=10**9),
                                        chain_viterbi(log_lik, EPS, max_exact_maps=0))
                for key, value in dict(
                        max_diff=diff.max().item(), mean_diff=diff.mean().item(),
                        argmax_agree=(exact.lam.argmax(-1) == approx.lam.argmax(-1)).double().mean().item(),
                        acc_exact=(exact.lam.argmax(-1) == paths).double().mean().item(),
                        acc_segment=(approx.lam.argmax(-1) == paths).double().mean().item(),
                        evidence_gap=(exact.log_evidence - approx.log_evidence) / m,
                        switches_exact=exact.expected_switches,
                        switches_segment=approx.expected_switches,
                        switches_planted=float((paths[:, 1:] != paths[:, :-1]).any(-1).sum()),
                        viterbi_same=float(same_path)).items():
                    stats.setdefault(key, []).append(value)
            worst = dict(max_diff=max(stats["max_diff"]), mean_diff=max(stats["mean_diff"]),
                         argmax_agree=min(stats["argmax_agree"]),
                         acc_exact=statistics.mean(stats["acc_exact"]),
                         acc_segment=statistics.mean(stats["acc_segment"]),
                         evidence_gap=max(stats["evidence_gap"], key=abs),
                         switch_ratio=min(stats["switches_segment"][i] / stats["switches_exact"][i]
                                          for i in range(seeds)),
                         viterbi_same=min(stats["viterbi_same"]))
            rows.append(dict(n=n, k=k, sep=sep, seeds=seeds, worst=worst, per_seed=stats))
            print(f"N={n} K={k} sep={sep:3.1f}  max|dlam| {worst['max_diff']:.3f}  mean|dlam| "
                  f"{worst['mean_diff']:.4f}  argmax agree {worst['argmax_agree']:.4f}  acc exact "
                  f"{worst['acc_exact']:.4f} segment {worst['acc_segment']:.4f}  evidence gap/ep "
                  f"{worst['evidence_gap']:+.3f}  switches segment/exact {worst['switch_ratio']:.3f}"
                  f"  viterbi same {worst['viterbi_same']:.0f}", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="M / 10 and one round")
    parser.add_argument("--agreement", action="store_true", help="accuracy of the segment route")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, help="the same M for every N (cost against N)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}  torch {torch.__version__}  "
          f"threads {torch.get_num_threads()}  {platform.processor() or platform.machine()}  "
          f"H={HORIZON} eps={EPS}", flush=True)
    if args.agreement:
        result: dict[str, Any] = dict(agreement=agreement(args.seeds))
    else:
        result = dict(timing=timing(1 if args.quick else args.rounds, args.quick, args.episodes))
    result.update(load_average=load, torch=torch.__version__, exact_chain_maps=EXACT_CHAIN_MAPS)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
