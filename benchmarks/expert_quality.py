"""Expert quality: the scripted PD expert against a randomly initialised network of the paper's shape.

Reports, on the same seeded episodes: mean episodic team reward, final distance to the assigned
landmark, collisions per episode (steps with any contact, and colliding agent pairs summed over
steps), success rate (agents within 0.1 of their landmark at the last step), and how often two
landmarks lie closer than two agent radii (where some contact cannot be avoided).

With --scenario (lga.env.scenarios; the scenario's default K and H unless --goals / --horizon) it
adds what a dynamic goal needs: z switches per agent and episode (for relay: arrivals), the
share of agent-steps whose goal differs from the one held at step 0; for swap, "settled
success": success among agents whose goal did not change in the last 10 steps (a goal taken
later cannot be reached in time); for relay, "completed": the share of agents that arrived at
every one of their K / N landmarks at least once (relay's "success" is near zero by design: an
agent that arrives turns to its next landmark, so only an arrival in the very last step counts).

With --vs-agents: success and collisions of the expert (noise 0.1) against N = K in three
settings of the static task: the paper's fixed arena [-1, 1]^2 with 25 steps; the arena scaled
as sqrt(N / 3) with 25 steps; and `lga.env.arenas.scaled_env_config` (arena and horizon scaled).
Colliding pairs are summed over an episode's steps; per agent-step they compare across horizons.

For scenarios whose agents share landmarks (gather, handoff) it adds the share of steps with two
agents on one landmark and, at the end, the agents' mean speed and contacts per agent (whether
those at one landmark settle); success there counts the ring a shared landmark's agents fit on
(lga.evaluation.episode_scores). --set FIELD=VALUE changes any EnvConfig field, --share-spacing 0
turns the expert's ring off.

    .venv/bin/python benchmarks/expert_quality.py [--episodes 20000] [--noise 0.1] [--scenario swap]
    .venv/bin/python benchmarks/expert_quality.py --scenario gather --set gather_mix=0 --set n_goals=3 \
        --set horizon=60 --episodes 500 [--share-spacing 0]
    .venv/bin/python benchmarks/expert_quality.py --vs-agents [--episodes 1000] [--agents 3,10,20,50]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import torch

from lga.config import SCENARIOS, EnvConfig, ExpertConfig, ModelConfig, scenario_config
from lga.env.arenas import scaled_env_config
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.rollout import Policy, rollout
from lga.env.scenarios import crowd_radius
from lga.evaluation import random_network

SETTLE_STEPS = 10


def quality(policy: Policy, config: EnvConfig, episodes: int, seed: int, noise: float) -> dict[str, float]:
    tr = rollout(NavEnv(config, batch_size=episodes), policy, seed=seed, noise=noise)
    z = tr.assignments  # [B, H, N]
    reach = config.success_radius + crowd_radius(z[:, -1], config.n_goals, config.agent_radius)  # [B, N]
    reached = tr.final_distance.double() < reach  # [B, N]
    settled = (z[:, -SETTLE_STEPS:] == z[:, -1:]).all(1)  # [B, N] same goal over the last steps
    row = {
        "team reward": float(tr.rewards.sum(dim=(1, 2)).mean()),
        "final distance": float(tr.final_distance.mean()),
        "steps with contact": float((tr.collisions.sum(-1) > 0).sum(1).float().mean()),
        "colliding pairs": float(tr.collisions.sum(dim=(1, 2)).float().mean() / 2),
        "success": float(reached.float().mean()),
    }
    row["pairs per agent-step"] = row["colliding pairs"] / (config.n_agents * config.horizon)
    if config.scenario != "static":
        row["switches/agent"] = float((z[:, 1:] != z[:, :-1]).sum(1).float().mean())
        row["changed steps"] = float((z != z[:, :1]).float().mean())
    if config.scenario in ("gather", "handoff"):
        counts = torch.nn.functional.one_hot(z, config.n_goals).sum(2)  # [B, H, K]
        row["shared steps"] = float((counts > 1).any(-1).float().mean())
        step = tr.positions[:, -1] - tr.positions[:, -2]  # [B, N, 2]
        row["end speed"] = float(torch.linalg.vector_norm(step, dim=-1).mean() / config.dt)
        row["end contacts"] = float(tr.collisions[:, -1].float().mean())
    if config.scenario == "swap":
        row["settled success"] = float(reached[settled].float().mean())
    if config.scenario == "relay":
        visited = torch.stack([(z == k).any(1) for k in range(config.n_goals)], -1)  # [B, N, K]
        arrived = torch.zeros_like(visited)  # arrival at k: held k at t and not at t + 1
        left = (z[:, :-1] != z[:, 1:])  # [B, H-1, N]
        for k in range(config.n_goals):
            arrived[..., k] = ((z[:, :-1] == k) & left).any(1)
        per_agent = config.n_goals // config.n_agents
        row["completed"] = float((arrived.sum(-1) >= per_agent).float().mean())
        assert bool((visited.sum(-1) <= per_agent).all())  # each agent holds only its own landmarks
    return row


def agents_table(agents: list[int], episodes: int, seed: int, noise: float) -> None:
    """The expert against N = K: fixed arena, scaled arena with 25 steps, scaled arena and horizon."""
    print(f"PD expert, noise {noise:g}, {episodes} episodes per cell (a quarter for N >= 50), "
          f"seed {seed}; 1-min load average {os.getloadavg()[0]:.2f}")
    header = (f"{'N':>3} {'setting':<28} {'arena':>6} {'H':>4} {'success':>8} {'colliding pairs':>16} "
              f"{'per agent-step':>15} {'final dist':>11}")
    print(header + "\n" + "-" * len(header))
    for n in agents:
        scaled = scaled_env_config(n)
        settings = {
            "fixed arena (paper)": EnvConfig(n_agents=n, n_goals=n),
            "scaled arena, 25 steps": replace(scaled, horizon=EnvConfig().horizon),
            "scaled arena and horizon": scaled,
        }
        m = episodes if n < 50 else max(episodes // 4, 1)
        for name, cfg in settings.items():
            start = time.perf_counter()
            r = quality(PDExpert(), cfg, m, seed, noise)
            print(f"{n:>3} {name:<28} {cfg.arena:>6.2f} {cfg.horizon:>4} {r['success']:>8.3f} "
                  f"{r['colliding pairs']:>16.1f} {r['pairs per agent-step']:>15.4f} "
                  f"{r['final distance']:>11.3f}   ({time.perf_counter() - start:.0f} s)", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20000)
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="static", choices=SCENARIOS)
    p.add_argument("--goals", type=int, default=None, help="K (default: the scenario's)")
    p.add_argument("--horizon", type=int, default=None, help="H (default: the scenario's)")
    p.add_argument("--vs-agents", action="store_true", help="the expert against N, fixed and scaled arena")
    p.add_argument("--agents", default="3,5,8,10,12,20,50", help="N values for --vs-agents")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="an EnvConfig field")
    p.add_argument("--share-spacing", type=float, default=None, help="the expert's ring (0: none)")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.vs_agents:
        episodes = 1000 if args.episodes == p.get_default("episodes") else args.episodes
        agents_table([int(a) for a in args.agents.split(",")], episodes, args.seed, args.noise)
        return
    given = {k: v for k, v in (("n_goals", args.goals), ("horizon", args.horizon)) if v is not None}
    for item in args.set:
        key, _, value = item.partition("=")
        given[key] = type(getattr(EnvConfig(), key))(float(value))
    cfg = scenario_config(args.scenario, **given)
    ring = {} if args.share_spacing is None else {"share_spacing": args.share_spacing}
    expert = PDExpert(ExpertConfig(**ring))
    m, seed = args.episodes, args.seed
    rows = {f"expert (noise {args.noise:.2g})": quality(expert, cfg, m, seed, args.noise),
            "expert (no noise)": quality(expert, cfg, m, seed, 0.0)}
    for j in range(3):
        net = random_network(cfg.obs_dim + 2, ModelConfig(), 10_000 + j)
        rows[f"random-init network {j}"] = quality(net.act, cfg, args.episodes, args.seed, 0.0)
    rows["zero action"] = quality(lambda obs, goal: torch.zeros_like(goal), cfg, m, seed, 0.0)
    env = NavEnv(cfg, batch_size=args.episodes)
    _, goals = env.reset(seed=args.seed)
    eye = torch.eye(cfg.n_goals, dtype=torch.bool)
    dist = torch.cdist(goals, goals).masked_fill(eye, float("inf"))  # landmark-landmark distances
    close = float((dist.amin(dim=(1, 2)) < 0.3).float().mean())
    keys = list(next(iter(rows.values())))
    print(f"scenario {cfg.scenario} (N={cfg.n_agents}, K={cfg.n_goals}, H={cfg.horizon}); {args.episodes} "
          f"episodes, seed {args.seed}; landmarks closer than 0.3 in {close:.1%} of them")
    widths = [max(12, len(k) + 2) for k in keys]
    print(f"{'policy':26s}" + "".join(f"{k:>{w}s}" for k, w in zip(keys, widths, strict=True)))
    for name, r in rows.items():
        print(f"{name:26s}" + "".join(f"{r[k]:{w}.3f}" for k, w in zip(keys, widths, strict=True)))


if __name__ == "__main__":
    main()
