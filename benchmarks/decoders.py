"""Assignment accuracy of lga on data the decoder is chosen for (issue 9): mpe2 simple_spread_v3
with discrete actions recorded through lga.record (categorical head), and lga's image scenario
(conv encoder). Measurement only (run on demand):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/decoders.py spread --episodes 200 --seeds 0
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import torch

from lga.config import preset_config
from lga.data import Demonstrations
from lga.evaluate import assignment_accuracy
from lga.methods import inferred_assignment
from lga.train import train


def spread_data(episodes: int, seed: int) -> Demonstrations:
    from lga.record import record
    from lga.spread import SpreadController, agent_positions, landmarks, make_env

    env = make_env()
    controller = SpreadController(env)
    return record(env, controller, landmarks, episodes, seed=seed, positions_fn=agent_positions,
                  assignments_fn=controller.assignments)


def measure(demos: Demonstrations, seed: int, iterations: int | None) -> dict[str, float]:
    cfg = replace(preset_config("lga"), seed=seed, threads=1)
    if iterations is not None:
        cfg = replace(cfg, iterations=iterations, max_iterations=iterations)
    t0 = time.perf_counter()
    result = train(demos, cfg)
    seconds = time.perf_counter() - t0
    lam = inferred_assignment(result.model, cfg, demos.unlabeled())
    assert demos.hidden_assignments is not None
    acc = assignment_accuracy(lam, demos.hidden_assignments)
    return {**acc, "seconds": seconds, "iterations": len(result.metrics)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data", choices=("spread", "image", "vector"))
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--iterations", type=int, default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"load average {os.getloadavg()[0]:.2f}")
    for seed in args.seeds:
        if args.data == "spread":
            demos = spread_data(args.episodes, seed)
        else:
            from lga.generate import generate_demonstrations
            demos = generate_demonstrations(args.episodes, seed=seed,
                                            **({"obs": "image"} if args.data == "image" else {}))
        r = measure(demos, seed, args.iterations)
        print(f"{args.data} M={args.episodes} seed={seed}: acc_step {r['acc_step']:.4f} acc_episode "
              f"{r['acc_episode']:.4f} iterations {r['iterations']} train {r['seconds']:.1f} s")


if __name__ == "__main__":
    main()
