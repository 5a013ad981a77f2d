"""mpe2's simple_spread rolled out for the tests, importing nothing of lga, so the same code runs
under either mpe2: the venv's 1.2.0 (simple_spread_v4) in the test process, and 1.1.1
(simple_spread_v3, installed by `make venv` into .venv/mpe2-1.1.1) in a child process:

    PYTHONPATH=.venv/mpe2-1.1.1 python tests/mpe2_reference.py IN.npz OUT.npz

IN holds the inputs of `scripted` and `seeded` per N; OUT their outputs and mpe2's version.
"""

from __future__ import annotations

import sys

import numpy as np

MPE2_V3 = "mpe2-1.1.1"  # the folder in the venv that holds mpe2 1.1.1


def parallel_env(**kwargs):
    """simple_spread_v3 where this mpe2 has it (1.1.1), else simple_spread_v4 (1.2.0), at its defaults."""
    try:
        from mpe2 import simple_spread_v3 as spread
    except ImportError:
        from mpe2 import simple_spread_v4 as spread
    return spread.parallel_env(**kwargs)


def _collisions(world, scenario):
    return [sum(scenario.is_collision(o, ag) for o in world.agents if o is not ag) for ag in world.agents]


def scripted(pos0: np.ndarray, landmarks: np.ndarray, actions: np.ndarray, seed: int):
    """One episode from a scripted scene with mpe2's continuous actions [H, N, 5]: positions,
    velocities and contact counts after each step."""
    n = pos0.shape[0]
    env = parallel_env(N=n, continuous_actions=True, max_cycles=actions.shape[0])
    env.reset(seed=seed)
    world, scenario = env.unwrapped.world, env.unwrapped.scenario
    for i, agent in enumerate(world.agents):
        agent.state.p_pos = pos0[i].copy()
        agent.state.p_vel = np.zeros(2)
    for k, lm in enumerate(world.landmarks):
        lm.state.p_pos = landmarks[k].copy()
    pos, vel, hits = [], [], []
    for t in range(actions.shape[0]):
        env.step({agent: actions[t, i] for i, agent in enumerate(env.agents)})
        pos.append(np.stack([ag.state.p_pos for ag in world.agents]))
        vel.append(np.stack([ag.state.p_vel for ag in world.agents]))
        hits.append(_collisions(world, scenario))
    env.close()
    return np.array(pos), np.array(vel), np.array(hits)


def seeded(n: int, seed: int, actions: np.ndarray) -> dict[str, np.ndarray]:
    """One episode of the env's own seeded scene with discrete actions [H, N]: what `lga record`
    reads (observations, rewards, terminations, truncations, world positions) at every step."""
    env = parallel_env(N=n, continuous_actions=False, max_cycles=actions.shape[0])
    obs, _ = env.reset(seed=seed)
    agents = list(env.possible_agents)
    out: dict[str, list] = {"obs": [], "rew": [], "term": [], "trunc": [], "pos": [], "landmarks": []}

    def world_state() -> None:
        out["obs"].append(np.stack([obs[a] for a in agents]))
        out["pos"].append(np.stack([ag.state.p_pos for ag in env.unwrapped.world.agents]))
        out["landmarks"].append(np.stack([lm.state.p_pos for lm in env.unwrapped.world.landmarks]))

    world_state()
    for t in range(actions.shape[0]):
        obs, rew, term, trunc, _ = env.step({a: int(actions[t, i]) for i, a in enumerate(agents)})
        world_state()
        out["rew"].append([rew[a] for a in agents])
        out["term"].append([term[a] for a in agents])
        out["trunc"].append([trunc[a] for a in agents])
    env.close()
    return {k: np.array(v) for k, v in out.items()}


def run_all(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every case of `inputs` (keys "<N>/pos0" ... as the test writes them) rolled out here."""
    out: dict[str, np.ndarray] = {}
    for n in sorted({int(k.split("/")[0]) for k in inputs}):
        pos0, lms, acts = inputs[f"{n}/pos0"], inputs[f"{n}/landmarks"], inputs[f"{n}/actions"]
        runs = [scripted(pos0[e], lms[e], acts[e], e) for e in range(len(pos0))]
        for j, name in enumerate(("pos", "vel", "hits")):
            out[f"{n}/{name}"] = np.stack([r[j] for r in runs])
        discrete = inputs[f"{n}/discrete"]
        for e in range(len(discrete)):
            for key, value in seeded(n, 100 + e, discrete[e]).items():
                out[f"{n}/seeded{e}/{key}"] = value
    return out


if __name__ == "__main__":
    import mpe2

    results = run_all(dict(np.load(sys.argv[1])))
    np.savez(sys.argv[2], version=np.array(mpe2.__version__), **results)
