"""The interface of a `NavEnv` backend, and the torch reference (`lga.env.physics`) as one.

A backend computes what `lga.env.physics.step` and `observe` compute, for B episodes, and can
bind a whole episode's buffers once (`recorder`), which at small B saves most of a step's cost.
`TorchPhysics` is the reference itself; `lga.env.fast.NumbaPhysics` the compiled CPU path.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch

from lga.config import EnvConfig
from lga.env.physics import Step, observe, step


@dataclass
class Record:
    """Time-major buffers a whole episode is written into (`Physics.recorder`)."""

    obs: torch.Tensor  # [H + 1, B, N, D] o^t; obs[0] is the reset's
    action: torch.Tensor  # [H, B, N, 2]
    pos: torch.Tensor  # [H + 1, B, N, 2] p^t; pos[0] is the start
    vel: torch.Tensor  # [B, N, 2] the latest v^t
    reward: torch.Tensor  # [H, B, N]
    contacts: torch.Tensor  # [H, B, N] long


# recorder(...)(t, action): step t from pos[t] and vel, written into the record's row t (t + 1
# for obs and pos), the clipped action included
RecordStep = Callable[[int, torch.Tensor], None]


class Physics(Protocol):
    """A backend of `NavEnv`: `lga.env.physics.step` and `observe` for B episodes."""

    def observe(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """o [B, N, D] of positions and velocities [B, N, 2]."""
        ...

    def step(self, pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor,
             goals: torch.Tensor, assignment: torch.Tensor) -> Step:
        """One step from p^t, v^t [B, N, 2] with actions [B, N, 2], goals G [B, K, 2] and z [B, N]."""
        ...

    def recorder(self, record: Record, goals: torch.Tensor, assignment: torch.Tensor) -> RecordStep:
        """A function doing step t of an episode with fixed goals and assignment into `record`."""
        ...


class TorchPhysics:
    """The reference as a `Physics`: any device, any float dtype, autograd."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = config

    def observe(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """`observe`."""
        return observe(pos, vel)

    def step(self, pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor,
             goals: torch.Tensor, assignment: torch.Tensor) -> Step:
        """`step` under this config."""
        return step(pos, vel, action, goals, assignment, self.config)

    def recorder(self, record: Record, goals: torch.Tensor, assignment: torch.Tensor) -> RecordStep:
        """`step`, its results copied into the record."""
        def record_step(t: int, action: torch.Tensor) -> None:
            record.action[t] = torch.clamp(action, -1.0, 1.0)
            out = self.step(record.pos[t], record.vel, record.action[t], goals, assignment)
            record.pos[t + 1], record.obs[t + 1], record.vel = out.pos, out.obs, out.vel
            record.reward[t], record.contacts[t] = out.reward, out.contacts
        return record_step
