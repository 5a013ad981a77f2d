"""How much the datasets lga generates change against the code of a git ref (default main).

Generates the same dataset (`--episodes` expert demonstrations, `--seed`) with today's code and
with git ref `--against`'s source (exported with `git archive`, run in a child process with it
first on PYTHONPATH), and prints for every array the largest absolute difference and the share
of values that differ at all; integer arrays are compared for equality. With `--agents N` the
dataset is also made at N agents in the scaled arena (`lga generate --scaled-arena`).

    .venv/bin/python benchmarks/dataset_drift.py --against main
    .venv/bin/python benchmarks/dataset_drift.py --against main --agents 10 --seed 1
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from env_throughput import exported_source

CHILD = r"""
import sys
import numpy as np
from lga.data.generate import generate_demonstrations
from lga.config import EnvConfig
episodes, seed, agents, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
configs = {"paper": EnvConfig()}
if agents:
    try:
        from lga.env.arenas import scaled_env_config
    except ImportError:  # before lga.env.arenas
        from lga.env.navenv import scaled_env_config
    configs[f"N={agents}"] = scaled_env_config(agents)
arrays = {}
for name, cfg in configs.items():
    for key, value in generate_demonstrations(episodes, seed=seed, env_config=cfg).arrays().items():
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            arrays[f"{name}/{key}"] = value
np.savez(out, **arrays)
"""


def generate(src: Path, episodes: int, seed: int, agents: int, out: Path) -> dict[str, np.ndarray]:
    env = {**os.environ, "PYTHONPATH": str(src)}
    subprocess.run([sys.executable, "-c", CHILD, str(episodes), str(seed), str(agents), str(out)],
                   check=True, env=env)
    with np.load(out) as data:
        return {k: data[k] for k in data.files}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", default="main", metavar="REF")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--agents", type=int, default=0, help="also N agents in the scaled arena")
    args = parser.parse_args(argv)
    src = exported_source(args.against)
    if src is None:
        print(f"git ref {args.against} not found here")
        return 1
    folder = Path(tempfile.mkdtemp(prefix="lga-dataset-drift-"))
    today = generate(Path(__file__).resolve().parent.parent / "src", args.episodes, args.seed,
                     args.agents, folder / "today.npz")
    ref = generate(src, args.episodes, args.seed, args.agents, folder / "ref.npz")
    print(f"{args.episodes} episodes, seed {args.seed}: today against {args.against}")
    for key in sorted(today):
        a, b = today[key], ref[key]
        if a.dtype.kind != "f":
            print(f"  {key:26s} {str(a.shape):20s} {'equal' if np.array_equal(a, b) else 'DIFFERENT'}")
            continue
        diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
        print(f"  {key:26s} {str(a.shape):20s} max |difference| {diff.max():.2e}, "
              f"share of values that differ {np.mean(diff > 0):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
