"""The fast path of `NavEnv` on the CPU: `lga.env.physics`'s `Physics` by the compiled kernels.

Float32 and float64 CPU tensors that autograd does not record; the results are the torch
reference's within float rounding (see `lga.env.kernels`). At small B a step is mostly call
overhead, so `recorder` binds the numpy views of a whole episode's buffers once. The kernels
do not check shapes: `NavEnv` does, before every call.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.env import kernels
from lga.env.backend import Record, RecordStep
from lga.env.physics import Step


def new_buffer(shape: tuple[int, ...], dtype: np.dtype[Any]) -> tuple[torch.Tensor, np.ndarray]:
    """A new CPU tensor and its numpy view, from numpy's allocator: at small sizes cheaper than
    torch.empty and its numpy view, and from 4 MiB on numpy asks Linux for transparent huge pages
    (madvise), so a fresh observation larger than glibc keeps for reuse does not fault once per
    4 KiB page as the kernel writes it (benchmarks/huge_pages.py).
    """
    a: np.ndarray = np.empty(shape, dtype)
    return torch.from_numpy(a), a


class NumbaPhysics:
    """`lga.env.physics.TorchPhysics` for B episodes on the CPU, one kernel call per step."""

    def __init__(self, config: EnvConfig, batch_size: int, dtype: torch.dtype) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"the numba backend runs float32 or float64, not {dtype}")
        self.config, self.dtype = config, dtype
        self.np_dtype = np_dtype = np.dtype(np.float32 if dtype == torch.float32 else np.float64)
        self.params = np.array(  # in the order of kernels.SENSITIVITY .. ZERO_BELOW
            [config.sensitivity, config.contact_margin, config.contact_force, config.dt,
             1 - config.damping, config.mass, 2 * config.agent_radius, config.collision_penalty,
             kernels.SOFTPLUS_ZERO_BELOW[np_dtype]], dtype=np_dtype)
        self.tile = kernels.tile_size(config.n_agents, batch_size)

    def observe(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """`lga.env.physics.observe`."""
        b, n = pos.shape[:2]
        obs, obs_np = new_buffer((b, n, self.config.obs_dim), self.np_dtype)
        kernels.observe_kernel(pos.numpy(), vel.numpy(), obs_np)
        return obs

    def step(self, pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor,
             goals: torch.Tensor, assignment: torch.Tensor) -> Step:
        """`lga.env.physics.step`, into new tensors."""
        b, n = pos.shape[:2]
        shapes = ((b, n, 2), (b, n, 2), (b, n, self.config.obs_dim), (b, n))
        (p, p_np), (v, v_np), (o, o_np), (r, r_np) = (new_buffer(s, self.np_dtype) for s in shapes)
        hits, hits_np = new_buffer((b, n), np.dtype(np.int64))
        clipped = np.empty((b, n, 2), self.np_dtype)  # written, not returned (`recorder` keeps it)
        kernels.step_kernel(pos.numpy(), vel.numpy(), action.numpy(), goals.numpy(),
                            assignment.numpy(), self.params, self.tile, p_np, v_np, clipped, o_np,
                            r_np, hits_np)
        return Step(p, v, o, r, hits)

    def recorder(self, record: Record, goals: torch.Tensor, assignment: torch.Tensor) -> RecordStep:
        """Step t reads pos[t] and vel and writes row t of the record (t + 1 for obs and pos).

        The record's vel alternates between two buffers: the one given (overwritten from the
        second step on) and a new one.
        """
        pos, obs, act = record.pos.numpy(), record.obs.numpy(), record.action.numpy()
        rew, hits = record.reward.numpy(), record.contacts.numpy()
        vels = [record.vel.contiguous(), torch.empty_like(record.vel)]  # v^t, v^{t+1}, swapped
        vel = [v.numpy() for v in vels]
        scene = (goals.numpy(), assignment.numpy(), self.params, self.tile)
        outputs = [(pos[t + 1], vel[(t + 1) % 2], act[t], obs[t + 1], rew[t], hits[t])
                   for t in range(len(act))]
        step = kernels.step_kernel

        def record_step(t: int, action: torch.Tensor) -> None:
            if action.dtype != self.dtype or not action.is_contiguous() or not action.is_cpu:
                action = action.to(device="cpu", dtype=self.dtype).contiguous()
            step(pos[t], vel[t % 2], action.numpy(), *scene, *outputs[t])
            record.vel = vels[(t + 1) % 2]

        return record_step
