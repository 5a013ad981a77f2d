"""Role recovery against the lineup roles (evaluation only: the labels are read here and in the
oracle, nowhere else).

For one team-half: each column's most frequent slot over the agent-steps where its player is
seen; the K slots are matched once to the N columns' roles by linear assignment on the
(column, slot) counts, maximising the agent-steps they share; a column is recovered when its
most frequent slot is the one matched to its role. Pooled over the match: 2 teams x 2 halves x
N columns player-halves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.data.dataset import Demonstrations


def slot_counts(slots: np.ndarray, k: int) -> np.ndarray:
    """How often each column is in each slot  [N, K].

    Args:
        slots: [..., N] int slot per (step, column), -1 where not counted.
        k: K.

    Returns:
        [N, K] counts.
    """
    flat = slots.reshape(-1, slots.shape[-1])
    return np.stack([np.bincount(col[col >= 0], minlength=k)[:k] for col in flat.T])


def role_recovery(slots: np.ndarray, k: int) -> dict[str, Any]:
    """Recovered columns of one team-half (the module docstring's rule).

    Args:
        slots: [..., N] int slot per (step, column), -1 where the player is not seen.
        k: K slots.

    Returns:
        {"recovered": count, "columns": N, "matched": [N] slot matched to each column's role,
        "mode": [N] each column's most frequent slot, "agreement": share of counted agent-steps
        in the matched slot}.
    """
    counts = slot_counts(slots, k)  # [N, K]
    rows, cols = linear_sum_assignment(-counts)
    matched = np.full(counts.shape[0], -1)
    matched[rows] = cols
    mode = counts.argmax(1)
    seen = counts.sum(1) > 0
    recovered = int(((mode == matched) & seen).sum())
    agreement = float(counts[rows, cols].sum() / max(counts.sum(), 1))
    return {"recovered": recovered, "columns": int(counts.shape[0]), "matched": matched.tolist(),
            "mode": mode.tolist(), "agreement": agreement}


def seen_argmax(lam: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Each observed agent-step's most probable slot, -1 elsewhere  [M, H, N]."""
    return np.where(present, lam.argmax(-1), -1)


def role_monitor(demos: Demonstrations) -> Callable[[int, torch.Tensor], dict[str, float]] | None:
    """A training monitor for data whose labels are lineup roles (goals unmatched slots): the
    recovered columns of the current weights' argmax, per iteration (for measurement only).

    Args:
        demos: an imported team (metadata["labels"] == "lineup-roles"), with `present`.

    Returns:
        The monitor, or None without presence.
    """
    if demos.present is None:
        return None
    present, k = demos.present, demos.n_goals
    m, h, n = present.shape

    def monitor(iteration: int, weights: torch.Tensor) -> dict[str, float]:
        lam = weights.view(m, h, n, k).cpu().numpy()
        return {"roles_recovered": float(role_recovery(seen_argmax(lam, present), k)["recovered"])}

    return monitor
