"""Expert quality: the scripted PD expert against a randomly initialised network of the paper's shape.

Reports, on the same seeded episodes: mean episodic team reward, final distance to the assigned
landmark, collisions per episode (steps with any contact, and colliding agent pairs summed over
steps), success rate (agents within 0.1 of their landmark at step 25), and how often two
landmarks lie closer than two agent radii (where some contact cannot be avoided).

    .venv/bin/python benchmarks/expert_quality.py [--episodes 20000] [--noise 0.1]
"""

from __future__ import annotations

import argparse

import torch

from lga.config import EnvConfig, ModelConfig
from lga.env import NavEnv
from lga.evaluate import random_network
from lga.expert import PDExpert
from lga.rollout import Policy, rollout


def quality(policy: Policy, episodes: int, seed: int, noise: float) -> dict[str, float]:
    tr = rollout(NavEnv(EnvConfig(), batch_size=episodes), policy, seed=seed, noise=noise)
    return {
        "team reward": float(tr.rewards.sum(dim=(1, 2)).mean()),
        "final distance": float(tr.final_distance.mean()),
        "steps with contact": float((tr.collisions.sum(-1) > 0).sum(1).float().mean()),
        "colliding pairs": float(tr.collisions.sum(dim=(1, 2)).float().mean() / 2),
        "success": float((tr.final_distance < 0.1).float().mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20000)
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rows = {f"expert (noise {args.noise:.2g})": quality(PDExpert(), args.episodes, args.seed, args.noise),
            "expert (no noise)": quality(PDExpert(), args.episodes, args.seed, 0.0)}
    for j in range(3):
        net = random_network(10, ModelConfig(), 10_000 + j)
        rows[f"random-init network {j}"] = quality(net.act, args.episodes, args.seed, 0.0)
    rows["zero action"] = quality(lambda obs, goal: torch.zeros_like(goal), args.episodes, args.seed, 0.0)
    env = NavEnv(EnvConfig(), batch_size=args.episodes)
    _, goals = env.reset(seed=args.seed)
    _, dist = env.contact(goals)  # landmark-landmark distances (diagonal inf)
    close = float((dist.amin(dim=(1, 2)) < 0.3).float().mean())
    keys = list(next(iter(rows.values())))
    print(f"{args.episodes} episodes, seed {args.seed}; landmarks closer than 0.3 in {close:.1%} of them")
    print(f"{'policy':26s}" + "".join(f"{k:>20s}" for k in keys))
    for name, r in rows.items():
        print(f"{name:26s}" + "".join(f"{r[k]:20.3f}" for k in keys))


if __name__ == "__main__":
    main()
