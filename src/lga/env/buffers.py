"""New CPU buffers from numpy's allocator, which asks Linux to back large ones with huge pages.

A fresh observation or a rollout's records are written once; with 4 KiB pages the page faults
of a buffer larger than glibc keeps for reuse (32 MiB) cost as much as the writes
(benchmarks/README.md, "Huge pages"). numpy advises the kernel (madvise) to use transparent huge
pages for allocations of 4 MiB and more; torch's allocator does not. The values are the same
either way.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

_NUMPY = {torch.float32: np.float32, torch.float64: np.float64, torch.int64: np.int64}


def numpy_backed(shape: tuple[int, ...], dtype: np.dtype[Any]) -> tuple[torch.Tensor, np.ndarray]:
    """A new CPU tensor and its numpy view (at small sizes also cheaper than torch.empty)."""
    a: np.ndarray = np.empty(shape, dtype)
    return torch.from_numpy(a), a


def empty(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """torch.empty, from numpy's allocator on the CPU where numpy has the dtype."""
    if device.type != "cpu" or dtype not in _NUMPY:
        return torch.empty(shape, dtype=dtype, device=device)
    return numpy_backed(shape, np.dtype(_NUMPY[dtype]))[0]
