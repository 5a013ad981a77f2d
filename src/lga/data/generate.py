"""Generate expert demonstrations with the batched environment, chunk by chunk."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from lga import __version__
from lga.config import EnvConfig, ExpertConfig
from lga.data.dataset import Demonstrations
from lga.env.expert import PDExpert
from lga.env.images import ImageView, render_dataset
from lga.env.navenv import NavEnv
from lga.env.physics import observe
from lga.env.rollout import rollout
from lga.models import EGOCENTRIC
from lga.progress import ProgressBar

# Episodes per batched rollout. Every chunk is simulated whole, and the last one cut to size,
# so the first M episodes of a seed are the same whatever M: a dataset of M episodes is the
# prefix of any larger one of the same seed.
CHUNK = 1024


def chunk_seeds(seed: int, n_chunks: int) -> list[int]:
    """Independent, reproducible seeds for each chunk of a run seeded with `seed`.

    Args:
        seed: the dataset seed.
        n_chunks: how many chunks.

    Returns:
        n_chunks 32-bit seeds from SeedSequence(seed).spawn; the first c are the same for any
        n_chunks >= c (what makes generation prefix-stable).
    """
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n_chunks)]


def generate_demonstrations(episodes: int, seed: int, env_config: EnvConfig | None = None,
                            expert_config: ExpertConfig | None = None, noise: float | None = None,
                            progress: bool = False, obs: str = "vector") -> Demonstrations:
    """M expert episodes, deterministic in `seed`; `noise` overrides the expert's action noise.

    The dataset is format 2: H + 1 observations and goal sets (the state after the last step
    included) and the agents' positions;

    Args:
        episodes: M, at least 1.
        seed: the dataset seed (the same seed gives the same bytes; prefix-stable).
        env_config: the environment (default: the paper's task).
        expert_config: the expert's gains and action noise.
        noise: overrides `expert_config.noise`.
        progress: show a progress bar.
        obs: "vector" (lga's observation) or "image": each agent's egocentric view (lga.env.images;
            other agents and the arena edge, never the landmarks) with its velocity as features.

    Returns:
        The demonstrations, with the hidden assignment for evaluation.

    Raises:
        ValueError: episodes < 1, or `obs` neither "vector" nor "image".
    """
    env_config = env_config or EnvConfig()
    expert_config = expert_config or ExpertConfig()
    if noise is not None:
        expert_config = replace(expert_config, noise=noise)
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be at least 1")
    expert = PDExpert(expert_config)
    n_chunks = -(-episodes // CHUNK)
    parts: dict[str, list[np.ndarray]] = {"obs": [], "act": [], "goals": [], "pos": [], "rew": [], "z": []}
    with ProgressBar(total=episodes, desc="generating", unit="ep", disable=not progress) as bar:
        for c, s in enumerate(chunk_seeds(seed, n_chunks)):
            b = min(CHUNK, episodes - c * CHUNK)
            env = NavEnv(env_config, batch_size=CHUNK, dtype=torch.float32)
            tr = rollout(env, expert, seed=s, noise=expert_config.noise)
            # The final observation and goal set (format 2): the state after the last step.
            final = observe(env.state.pos, env.state.vel)  # [B, N, D]
            parts["obs"].append(torch.cat([tr.observations, final[:, None]], 1)[:b].numpy())
            parts["act"].append(tr.actions[:b].numpy())
            parts["goals"].append(torch.cat([tr.goals, env.state.goals[:, None]], 1)[:b].numpy())
            parts["pos"].append(tr.positions[:b].numpy())
            parts["rew"].append(tr.rewards[:b].numpy())
            parts["z"].append(tr.assignments[:b].numpy())
            bar.update(b)
    metadata = {
        "env": env_config.to_dict(), "expert": {"name": "PDExpert", **expert_config.to_dict()},
        "noise": expert_config.noise, "seed": seed, "episodes": episodes,
        "versions": {"lga": __version__, "torch": torch.__version__, "numpy": np.__version__},
    }
    observations, features = np.concatenate(parts["obs"]), None
    if obs == "image":
        view = ImageView.of(env_config)
        metadata["observation"] = {"kind": EGOCENTRIC, **view.to_dict()}
        observations, features = render_dataset(observations, view), observations[..., 0:2].copy()
    elif obs != "vector":
        raise ValueError(f"obs={obs!r}: use 'vector' or 'image'")
    return Demonstrations.from_arrays(
        observations=observations, actions=np.concatenate(parts["act"]), features=features,
        goals=np.concatenate(parts["goals"]), rewards=np.concatenate(parts["rew"]),
        assignments=np.concatenate(parts["z"]), metadata=metadata,
        positions=np.concatenate(parts["pos"]))
