"""Animated GIFs of one episode: a goal-conditioned policy driving the PettingZoo adapter.

Each agent is handed its assigned landmark, ``infos[agent]["goal"]``, the re-tasking input a
deployed policy receives (never the assignment index); frames come from the adapter's own
``rgb_array`` renderer, so a GIF shows exactly the scene the environment simulates.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw

from lga.config import EnvConfig
from lga.env.pettingzoo import NavParallelEnv
from lga.errors import InputError
from lga.io import atomic_write
from lga.models import GaussianPolicy

# pi(a | o, g): obs [B, N, D], goal [B, N, 2] (absolute) -> action [B, N, 2]; as lga.env.rollout.Policy
PolicyFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
TEXT_COLOR = (60, 60, 60)
CONTACT_COLOR = (220, 0, 0)


def as_policy(model_or_policy: GaussianPolicy | PolicyFn) -> PolicyFn:
    """The (obs, goal) -> action callable of a trained decoder, or the callable itself.

    Args:
        model_or_policy: a decoder (put in eval mode; its mean action is used) or a callable.

    Returns:
        (obs [B, N, D], goal [B, N, 2]) -> action [B, N, 2].

    Raises:
        TypeError: neither a GaussianPolicy nor callable.
    """
    if isinstance(model_or_policy, GaussianPolicy):
        return model_or_policy.eval().act
    if not callable(model_or_policy):
        raise TypeError("expected a GaussianPolicy or a policy callable, got "
                        f"{type(model_or_policy).__name__}")
    return model_or_policy


def _annotate(frame: np.ndarray, t: int, horizon: int, contacts: int) -> Image.Image:
    """The frame with its step counter and contact count written in the top left corner.

    The counter also keeps consecutive frames distinct, so the GIF writer cannot merge the
    still frames of agents resting on their landmarks and every step stays one frame.
    """
    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    draw.text((6, 4), f"t = {t}/{horizon}", fill=TEXT_COLOR)
    if contacts:
        draw.text((6, 16), f"contacts: {contacts}", fill=CONTACT_COLOR)
    return img


def render_gif(model_or_policy: GaussianPolicy | PolicyFn, out_path: str | Path, seed: int = 0,
               options: dict[str, Any] | None = None, fps: int = 10,
               env_config: EnvConfig | None = None, render_size: int = 400) -> Path:
    """Roll out one episode and write it as an animated GIF (H + 1 frames, start included).

    `options` are the environment's reset options (agent_pos, landmark_pos, assignment,
    schedule, landmark_vel); the env's scenario (env_config) runs as in training; the
    rest of the scene is drawn from `seed`. The policy acts deterministically (its mean action
    for a GaussianPolicy). The file is written atomically: an interruption leaves no partial GIF.

    Args:
        model_or_policy: a trained decoder or an (obs, goal) -> action callable.
        out_path: the GIF to write (its folder is created).
        seed: the episode's reset seed.
        options: reset options; None: the scene is all drawn from the seed.
        fps: frames per second of the GIF, at least 1.
        env_config: the environment (default: the paper's task).
        render_size: pixels per side of each frame.

    Returns:
        The path written.

    Raises:
        InputError: fps < 1, or reset options the env refuses.
    """
    if fps < 1:
        raise InputError(f"fps={fps}: must be at least 1 frame per second")
    policy = as_policy(model_or_policy)
    env = NavParallelEnv(env_config, render_mode="rgb_array", render_size=render_size)
    horizon = env.config.horizon
    try:
        obs, infos = env.reset(seed=seed, options=options)
    except ValueError as e:
        raise InputError(f"options: {e}") from None
    agents = env.possible_agents

    def contacts(infos: dict[str, dict]) -> int:
        return sum(int(infos[a]["collisions"]) for a in agents) // 2  # pairs in contact

    def frame() -> np.ndarray:
        out = env.render()
        assert out is not None  # render_mode is rgb_array
        return out

    frames = [_annotate(frame(), 0, horizon, contacts(infos))]
    t = 0
    while env.agents:
        o = torch.as_tensor(np.stack([obs[a] for a in agents]))[None]  # [1, N, D]
        g = torch.as_tensor(np.stack([infos[a]["goal"] for a in agents]))[None]  # [1, N, 2]
        with torch.no_grad():
            u = policy(o, g)[0].detach().cpu().numpy()
        obs, _, _, _, infos = env.step({a: u[i] for i, a in enumerate(agents)})
        t += 1
        frames.append(_annotate(frame(), t, horizon, contacts(infos)))
    env.close()
    path = Path(out_path)
    with atomic_write(path) as f:
        frames[0].save(f, format="GIF", save_all=True, append_images=frames[1:],
                       duration=round(1000 / fps), loop=0)
    return path
