"""The bounds a dataset's continuous actions are clipped at, read off the data (the decoder's
censored Gaussian scores actions on them: lga.models, docs/decisions/clipped-actions.md).
"""

from __future__ import annotations

import numpy as np

from lga.data.dataset import Demonstrations

CLIPPED_SHARE = 0.01  # a bound holds at least this share of a dimension's actions
CLIPPED_OVER_INSIDE = 10  # and this many times as many as any value inside the range


def clipping_bounds(demos: Demonstrations) -> tuple[tuple[float | None, float | None], ...]:
    """Per action dimension, the (low, high) the actions are clipped at, read off the data.

    An extreme held by at least CLIPPED_SHARE of the observed actions (and by two), and, where
    values inside the range repeat, by CLIPPED_OVER_INSIDE times as many as any of them, is a
    point mass at the edge: a clipped action has one, a continuous or merely rounded one does
    not (lga's expert saturates at +-1 on 11 % of its actions). None where the extreme is not one.

    Args:
        demos: continuous actions [M, H, N, A] (padding and unseen agent-steps not read).

    Returns:
        A (low, high) pair per dimension, () when no dimension is clipped.
    """
    keep = demos.agent_mask()
    actions = demos.actions.reshape(-1, demos.actions.shape[-1]) if keep is None else demos.actions[keep]
    bounds: list[tuple[float | None, float | None]] = []
    for column in np.asarray(actions, dtype=np.float64).T:
        values, counts = np.unique(column, return_counts=True)
        if len(values) < 3:  # no inside to compare with
            bounds.append((None, None))
            continue
        inside = int(counts[1:-1].max())  # above 1 where values repeat anyway (rounded data)
        enough = max(2.0, CLIPPED_SHARE * len(column), CLIPPED_OVER_INSIDE * inside if inside > 1 else 0)
        bounds.append((float(values[0]) if counts[0] >= enough else None,
                       float(values[-1]) if counts[-1] >= enough else None))
    return tuple(bounds) if any(b is not None for pair in bounds for b in pair) else ()
