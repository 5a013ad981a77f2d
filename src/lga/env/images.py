"""Egocentric image observations of lga's navigation task (`lga generate --obs image`).

Each agent sees a SIZE x SIZE window of half-width VIEW centred on itself: channel 0 the other
agents (discs of the agent radius, anti-aliased over a pixel), channel 1 what lies outside the
arena [-arena, arena]^2. The landmarks are never drawn: which one an agent heads for must come
from the goal input, as in the vector case. The image is rendered from the vector observation
alone (own position and the others' relative positions), so a trained image decoder can be
rolled out in the vector env (`render_observations`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig


@dataclass(frozen=True)
class ImageView:
    """How the egocentric images are drawn."""

    size: int = 32  # pixels per side
    view: float = 1.0  # half-width of the window around the agent, in arena units
    agent_radius: float = 0.15
    arena: float = 1.0

    @classmethod
    def of(cls, env: EnvConfig, size: int = 32, view: float = 1.0) -> ImageView:
        """The view of an environment: its agent radius and arena.

        Args:
            env: the environment the images show.
            size: pixels per side.
            view: half-width of the window around the agent, in world units.

        Returns:
            The view.
        """
        return cls(size=size, view=view, agent_radius=env.agent_radius, arena=env.arena)

    @classmethod
    def of_dict(cls, metadata: dict[str, Any]) -> ImageView:
        """The view a dataset's metadata["observation"] describes.

        Args:
            metadata: dataset metadata with an "observation" entry (its "kind" is skipped).

        Returns:
            The view; a missing entry is a KeyError, an unknown field a TypeError.
        """
        return cls(**{k: v for k, v in metadata["observation"].items() if k != "kind"})

    def to_dict(self) -> dict[str, Any]:
        """The view's fields, for metadata["observation"] and DecoderSpec.render.

        Returns:
            {"size", "view", "agent_radius", "arena"}.
        """
        return asdict(self)


def render_observations(obs: torch.Tensor, view: ImageView) -> torch.Tensor:
    """Egocentric images from lga's vector observations: obs [..., 4 + 2 (N - 1)] -> uint8
    [..., 2, S, S] (row 0 is the top of the window, +y).

    Args:
        obs: [..., 4 + 2 (N - 1)] observations in lga's layout (any float dtype).
        view: how to draw.

    Returns:
        [..., 2, S, S] uint8 on obs's device: channel 0 the other agents (255 inside a disc,
        anti-aliased over one pixel), channel 1 255 outside the arena.
    """
    s, px = view.size, 2 * view.view / view.size
    centres = (torch.arange(s, dtype=torch.float32) + 0.5) * px - view.view  # [S]
    gx, gy = centres[None, :], centres.flip(0)[:, None]  # [1, S], [S, 1]
    obs = obs.float()
    pos = obs[..., 2:4]  # [..., 2]
    rel = obs[..., 4:].unflatten(-1, (-1, 2))  # [..., N-1, 2]
    dx, dy = gx - rel[..., 0, None, None], gy - rel[..., 1, None, None]  # [..., N-1, S, S]
    dist = torch.sqrt(dx ** 2 + dy ** 2)
    agents = ((view.agent_radius - dist) / px + 0.5).clamp(0, 1).amax(-3)  # [..., S, S]
    x, y = pos[..., 0, None, None] + gx, pos[..., 1, None, None] + gy  # [..., S, S] absolute
    outside = ((x.abs() > view.arena) | (y.abs() > view.arena)).float()
    return (torch.stack([agents, outside], dim=-3) * 255).round().to(torch.uint8)


def render_dataset(obs: np.ndarray, view: ImageView, chunk: int = 64) -> np.ndarray:
    """`render_observations` over a dataset's observations [M, H+1, N, D], in chunks of episodes
    -> [M, H+1, N, 2, S, S] uint8.

    Args:
        obs: [M, T, N, D] vector observations (numpy).
        view: how to draw.
        chunk: episodes rendered at a time (bounds the intermediate [c, T, N, N-1, S, S]).

    Returns:
        [M, T, N, 2, S, S] uint8.
    """
    parts = [render_observations(torch.from_numpy(obs[s:s + chunk]), view).numpy()
             for s in range(0, len(obs), chunk)]
    return np.concatenate(parts)
