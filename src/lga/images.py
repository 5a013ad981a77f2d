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
        return cls(size=size, view=view, agent_radius=env.agent_radius, arena=env.arena)

    @classmethod
    def of_dict(cls, metadata: dict[str, Any]) -> ImageView:
        """The view a dataset's metadata["observation"] describes."""
        return cls(**{k: v for k, v in metadata["observation"].items() if k != "kind"})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def render_observations(obs: torch.Tensor, view: ImageView) -> torch.Tensor:
    """Egocentric images from lga's vector observations: obs [..., 4 + 2 (N - 1)] -> uint8
    [..., 2, S, S] (row 0 is the top of the window, +y)."""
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
    -> [M, H+1, N, 2, S, S] uint8."""
    parts = [render_observations(torch.from_numpy(obs[s:s + chunk]), view).numpy()
             for s in range(0, len(obs), chunk)]
    return np.concatenate(parts)
