"""The `lga` rows of env_throughput.py, run in a child process whose `lga` is one version's source.

env_throughput.py starts one worker per version (today's working tree, and a git ref exported
with `git archive`), each with that source first on PYTHONPATH, so the versions run side by side
in interleaved rounds. One JSON request per line on stdin, one answer per line on stdout:

    {"build": [kind, n_agents, batch_size, seed, threads]} -> {"row": index}
    {"run": index, "units": count}                          -> {"seconds": seconds}

kind: "episodes" (reset + 25 steps through `step`), "steps" (the same steps, resets untimed) or
"rollout" (`NavEnv.rollout_episode`, the policy replaying the same pre-drawn actions). Only the
API every version has is used: NavEnv(config, batch_size), reset(), step(action),
rollout_episode(policy).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

HORIZON = 25

# run(units) runs that many units (episodes, steps or copies) and returns the seconds that count.
Runner = Callable[[int], float]


def timed(body: Callable[[int], None]) -> Runner:
    def run(units: int) -> float:
        start = time.perf_counter()
        body(units)
        return time.perf_counter() - start
    return run


def random_actions(batch: int, n: int, seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand(batch, n, 2, generator=gen) * 2 - 1 for _ in range(HORIZON)]


def episodes(env: Any, actions: list[Any]) -> Runner:
    """Whole episodes through reset / step (NavEnv, or a PettingZoo env with action dicts)."""
    def body(units: int) -> None:
        for _ in range(units):
            env.reset()
            for a in actions:
                env.step(a)
    return timed(body)


def steps_only(env: Any, actions: list[torch.Tensor]) -> Runner:
    """HORIZON steps per unit, each unit after an untimed reset."""
    def run(units: int) -> float:
        total = 0.0
        for _ in range(units):
            env.reset()
            start = time.perf_counter()
            for a in actions:
                env.step(a)
            total += time.perf_counter() - start
        return total
    return run


def rollout_episodes(env: Any, actions: list[torch.Tensor]) -> Runner:
    """Whole episodes through NavEnv.rollout_episode, the policy replaying the actions."""
    t = [0]

    def replay(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        a = actions[t[0] % HORIZON]
        t[0] += 1
        return a

    def body(units: int) -> None:
        for _ in range(units):
            env.rollout_episode(replay)
    return timed(body)


def build(kind: str, n: int, batch: int, seed: int) -> Runner:
    from lga.config import EnvConfig

    try:
        from lga.env.navenv import NavEnv
    except ImportError:  # a ref from before lga.env was a package
        from lga.env import NavEnv  # type: ignore[no-redef]

    env = NavEnv(EnvConfig(n_agents=n, n_goals=n, horizon=HORIZON), batch_size=batch)
    actions = random_actions(batch, n, seed)
    return {"episodes": episodes, "steps": steps_only, "rollout": rollout_episodes}[kind](env, actions)


def serve() -> None:
    rows: list[Runner] = []
    for line in sys.stdin:
        request = json.loads(line)
        if "build" in request:
            kind, n, batch, seed, threads = request["build"]
            torch.set_num_threads(threads)
            rows.append(build(kind, n, batch, seed))
            answer: dict[str, Any] = {"row": len(rows) - 1}
        else:
            answer = {"seconds": rows[request["run"]](request["units"])}
        print(json.dumps(answer), flush=True)


if __name__ == "__main__":
    serve()
