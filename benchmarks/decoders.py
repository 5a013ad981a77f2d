"""Assignment accuracy of lga on data the decoder is chosen for (issue 9): mpe2 simple_spread_v3
with discrete actions recorded through lga.data.record (categorical head), and lga's image scenario
(conv encoder). Measurement only (run on demand):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/decoders.py spread --episodes 200 --seeds 0
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/decoders.py image --episodes 500 --seeds 0 1 2
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/decoders.py spread --episodes 500 --seeds 0 1 2 --restarts 3

lga and the oracle (the hidden labels, the same decoder) on the same data; reward normalised
against the expert that made the data (random-init decoders 0 for lga's env; uniform actions
0 for mpe2).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.evaluation import assignment_accuracy, evaluate
from lga.methods import inferred_assignment
from lga.models import Inputs
from lga.trainer import train


def spread_data(episodes: int, seed: int) -> Demonstrations:
    from lga.data.record import record
    from lga.data.spread import SpreadController, agent_positions, landmarks, make_env

    env = make_env()
    controller = SpreadController(env)
    return record(env, controller, landmarks, episodes, seed=seed, positions_fn=agent_positions,
                  assignments_fn=controller.assignments)


def spread_reward(policy: Callable[[Any, dict[str, Any]], dict[str, int]], episodes: int, seed: int) -> float:
    """Mean team reward (the agents' rewards summed over the episode) of a policy in mpe2's
    simple_spread_v3 on held-out seeds; the policy gets the controller (its episode assignment).
    """
    from lga.data.record import episode_seeds
    from lga.data.spread import SpreadController, make_env

    env = make_env()
    ctl = SpreadController(env, noise=0.0)
    totals = []
    for s in episode_seeds(10_000 + seed, episodes):
        obs, infos = env.reset(seed=s)
        ctl.reset(s)
        total = 0.0
        while env.agents:
            obs, rew, _, _, infos = env.step(policy(ctl, obs))
            total += float(sum(rew.values()))
        totals.append(total)
    return float(np.mean(totals))


def spread_scores(models: dict[str, Any], episodes: int, seed: int) -> dict[str, float]:
    """Normalised reward (random 0, the noiseless controller 1) of trained discrete decoders."""
    from lga.data.spread import agent_positions, landmarks

    rng = np.random.default_rng(seed)

    def learned(model: Any) -> Callable[[Any, dict[str, Any]], dict[str, int]]:
        def policy(ctl: Any, obs: dict[str, Any]) -> dict[str, int]:
            o = torch.from_numpy(np.stack([obs[a] for a in ctl.agents])).float()  # [N, 18]
            goal = landmarks(ctl.env, obs, {})[ctl.assignment] - agent_positions(ctl.env, obs, {})
            act = model.mean_action(Inputs(o, None, torch.from_numpy(goal).float()))
            return {a: int(u) for a, u in zip(ctl.agents, act, strict=True)}
        return policy

    random = spread_reward(lambda ctl, obs: {a: int(rng.integers(0, 5)) for a in ctl.agents}, episodes, seed)
    expert = spread_reward(lambda ctl, obs: ctl(obs, {}), episodes, seed)
    out = {"random_reward": random, "controller_reward": expert}
    for name, model in models.items():
        reward = spread_reward(learned(model), episodes, seed)
        out[f"{name}_normalised"] = (reward - random) / (expert - random)
    return out


def measure(demos: Demonstrations, seed: int, iterations: int | None, method: str = "lga",
            restarts: int = 1) -> dict[str, Any]:
    cfg = replace(preset_config(method), seed=seed, threads=1, restarts=restarts)  # type: ignore[arg-type]
    if iterations is not None:
        cfg = replace(cfg, iterations=iterations, max_iterations=iterations)
    t0 = time.perf_counter()
    result = train(demos, cfg)
    seconds = time.perf_counter() - t0
    lam = inferred_assignment(result.model, cfg, demos.unlabeled() if method != "oracle" else demos)
    assert demos.hidden_assignments is not None
    acc = assignment_accuracy(lam, demos.hidden_assignments, demos.step_mask())
    return {**acc, "seconds": seconds, "iterations": len(result.metrics), "model": result.model,
            "restart": result.restart}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data", choices=("spread", "image", "vector"))
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--methods", nargs="+", default=["lga", "oracle"])
    p.add_argument("--eval-episodes", type=int, default=100, help="reward rollouts (0: none)")
    p.add_argument("--restarts", type=int, default=1, help="EM restarts (TrainConfig.restarts)")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"load average {os.getloadavg()[0]:.2f}")
    for seed in args.seeds:
        if args.data == "spread":
            demos = spread_data(args.episodes, seed)
        else:
            from lga.data.generate import generate_demonstrations
            demos = generate_demonstrations(args.episodes, seed=seed,
                                            **({"obs": "image"} if args.data == "image" else {}))
        models = {}
        for method in args.methods:
            r = measure(demos, seed, args.iterations, method, args.restarts)
            models[method] = r["model"].eval()
            line = (f"{args.data} M={args.episodes} seed={seed} {method}: acc_step {r['acc_step']:.4f} "
                    f"acc_episode {r['acc_episode']:.4f} iterations {r['iterations']} "
                    f"train {r['seconds']:.1f} s restart {r['restart']}")
            if args.data != "spread" and args.eval_episodes:
                ev = evaluate(models[method], EnvConfig(), episodes=args.eval_episodes, seed=1000 + seed)
                line += f" normalised_reward {ev['normalised_reward']:.4f}"
            print(line, flush=True)
        if args.data == "spread" and args.eval_episodes:
            print(spread_scores(models, args.eval_episodes, seed), flush=True)


if __name__ == "__main__":
    main()
