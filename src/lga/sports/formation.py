"""The goal proposer: formation slots that move with the team, from positions alone.

A formation is K slot offsets s_k [K, 2] and a team reference r_t [F, 2] (where the team is at
frame t); slot k's goal at frame t is r_t + s_k. It is fitted as Bialkowski et al. (2014) fit
theirs, by EM with a per-frame Hungarian step, on partly seen frames:

1. r_t starts as the mean of the players seen at t, and the slots as k-means of the seen
   positions relative to it (scipy's kmeans2, k-means++ from the seed);
2. each frame's seen players are assigned to distinct slots by linear assignment, minimising
   sum_i |x_i - r_t - s_sigma(i)|^2;
3. r_t's estimate at frame t is mean_i (x_i - s_sigma(i)) over the seen players, averaged
   causally with the past frames' estimates (weights: the players seen, halving every
   `half_life` seconds), so the reference never reads the future and frames with few players
   lean on the frames before; s_k is the mean of x_i - r_t over the pairs assigned to k, the
   slots then centred (mean zero: the reference carries the team's position);
4. repeat 2-3; several starts (seeds) are compared by their objective, the mean squared
   distance of a seen player to his slot (a Gaussian's log evidence up to constants), never by
   labels, and the best is kept.

`fit_template` is the identity reference: the same fit with each column held in its own slot,
so its slots are the players' mean team-relative positions (it reads who is who).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment
from scipy.signal import lfilter

from lga.errors import InputError

HALF_LIFE = 1.0  # seconds: the team reference's causal average halves its weight on the past this fast


@dataclass(frozen=True)
class Formation:
    """Slots, the team reference and the per-frame assignment of one fit."""

    slots: np.ndarray  # [K, 2] offsets from the reference, mean zero
    reference: np.ndarray  # [F, 2] where the team is at each frame
    assignment: np.ndarray  # [F, N] int slot of each seen player, -1 where unseen
    objective: float  # mean squared distance (m^2) of a seen player to his slot
    seed: int = 0
    starts: tuple[float, ...] = ()  # every start's objective, in seed order

    def goals(self) -> np.ndarray:
        """Each slot's position at each frame, r_t + s_k  [F, K, 2]."""
        return self.reference[:, None, :] + self.slots[None, :, :]


def causal_reference(estimate: np.ndarray, weight: np.ndarray, rate: float,
                     half_life: float = HALF_LIFE) -> np.ndarray:
    """The weighted causal average of per-frame estimates  [F, 2]: frame t averages the frames
    s <= t with weight w_s 2^(-(t - s) / (half_life rate)); frames before the first weight
    take the first average, and frames whose weights have all decayed away the last one.

    Args:
        estimate: [F, 2] per-frame estimates (any value where weight is 0).
        weight: [F] non-negative weights (the players seen).
        rate: frames per second.
        half_life: seconds.

    Returns:
        [F, 2] float64.
    """
    decay = 0.5 ** (1.0 / (half_life * rate))
    est = np.where(weight[:, None] > 0, estimate, 0.0)
    num = lfilter([1.0], [1.0, -decay], weight[:, None] * est, axis=0)  # [F, 2]
    den = lfilter([1.0], [1.0, -decay], weight)  # [F]
    ok = den > 1e-12 * max(float(weight.max()), 1.0)
    if not ok.any():
        raise InputError("positions: no player of the team is seen in any frame")
    # where the weight has decayed away (a long stretch with nobody seen) the last average holds
    last = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))
    last[last < 0] = int(np.argmax(ok))
    return num[last] / den[last, None]


def assign_slots(x: np.ndarray, reference: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Per-frame linear assignment of the seen players to distinct slots  [F, N] (-1 unseen).

    Args:
        x: [F, N, 2] positions, NaN where unseen.
        reference: [F, 2] the team reference.
        slots: [K, 2] offsets, K >= N.

    Returns:
        [F, N] int64 slot indices minimising each frame's summed squared distance.
    """
    seen = ~np.isnan(x[..., 0])  # [F, N]
    out = np.full(seen.shape, -1, dtype=np.int64)
    rel = x - reference[:, None, :]  # [F, N, 2]
    cost = ((rel[:, :, None, :] - slots[None, None]) ** 2).sum(-1)  # [F, N, K]
    for t in np.flatnonzero(seen.any(1)):
        who = np.flatnonzero(seen[t])
        rows, cols = linear_sum_assignment(cost[t, who])
        out[t, who[rows]] = cols
    return out


def _update(x: np.ndarray, seen: np.ndarray, assignment: np.ndarray, slots: np.ndarray,
            rate: float, fit_slots: bool) -> tuple[np.ndarray, np.ndarray]:
    """The reference from the assignment, then (with fit_slots) the slots: step 3."""
    k = len(slots)
    offset = slots[np.clip(assignment, 0, k - 1)]  # [F, N, 2]
    count = seen.sum(1)  # [F]
    diff = np.where(seen[..., None], x - offset, 0.0)
    estimate = diff.sum(1) / np.maximum(count, 1)[:, None]
    reference = causal_reference(estimate, count.astype(np.float64), rate)
    if not fit_slots:
        return reference, slots
    rel = x - reference[:, None, :]
    new = slots.copy()
    for j in range(k):
        pick = seen & (assignment == j)
        if pick.any():
            new[j] = rel[pick].mean(0)
    return reference, new - new.mean(0)


def _objective(x: np.ndarray, seen: np.ndarray, assignment: np.ndarray, reference: np.ndarray,
               slots: np.ndarray) -> float:
    rel = x - reference[:, None, :] - slots[np.clip(assignment, 0, len(slots) - 1)]
    return float((rel[seen] ** 2).sum(-1).mean())


def _fit_one(x: np.ndarray, rate: float, k: int, seed: int, iterations: int,
             slots: np.ndarray | None) -> Formation:
    seen = ~np.isnan(x[..., 0])
    count = seen.sum(1)
    mean = np.where(seen[..., None], x, 0.0).sum(1) / np.maximum(count, 1)[:, None]
    reference = causal_reference(mean, count.astype(np.float64), rate)
    fit_slots = slots is None
    if slots is None:
        rel = (x - reference[:, None, :])[seen]  # [R, 2]
        slots, _ = kmeans2(rel, k, minit="++", seed=np.random.default_rng(seed))
        slots = slots - slots.mean(0)
    assignment = assign_slots(x, reference, slots)
    for _ in range(iterations):
        reference, slots = _update(x, seen, assignment, slots, rate, fit_slots)
        new = assign_slots(x, reference, slots)
        if np.array_equal(new, assignment):
            break
        assignment = new
    return Formation(slots=slots, reference=reference, assignment=assignment,
                     objective=_objective(x, seen, assignment, reference, slots), seed=seed)


def fit_formation(x: np.ndarray, rate: float, k: int | None = None, seed: int = 0, starts: int = 1,
                  iterations: int = 20, slots: np.ndarray | None = None) -> Formation:
    """The label-free formation of positions x, best of `starts` k-means starts by objective.

    Args:
        x: [F, N, 2] one team's positions in metres (attacking +x), NaN where unseen.
        rate: frames per second (the reference's half-life is in seconds).
        k: slots K (default N).
        seed: the first start's seed; start j uses seed + j.
        starts: k-means starts compared by their objective.
        iterations: EM iterations per start (it stops earlier once the assignment is fixed).
        slots: [K, 2] given slots: only the reference and the assignment are fitted (e.g. a
            training half's slots on a test half).

    Returns:
        The best start's Formation, every start's objective in `starts`.
    """
    if x.ndim != 3 or x.shape[-1] != 2:
        raise InputError(f"positions: shape {x.shape}, expected [F, N, 2]")
    n = x.shape[1]
    k = n if k is None else k
    if k < n:
        raise InputError(f"slots: K={k} for N={n} players; give K >= N")
    if slots is not None:
        return _fit_one(x, rate, len(slots), seed, iterations, np.asarray(slots, dtype=np.float64))
    fits = [_fit_one(x, rate, k, seed + j, iterations, None) for j in range(max(1, starts))]
    best = min(fits, key=lambda f: f.objective)
    return Formation(best.slots, best.reference, best.assignment, best.objective, best.seed,
                     tuple(f.objective for f in fits))


def reference_without(formation: Formation, x: np.ndarray, rate: float) -> np.ndarray:
    """The team reference refitted once per column with that column's detections left out
    [N, F, 2] (the others keep their slots): what a ghost rollout of that player may read, since
    the reference averages the players seen and would carry his real path into his own goals.

    Args:
        formation: the fit whose slots and assignment are kept.
        x: [F, N, 2] the positions it was fitted on, NaN where unseen.
        rate: frames per second.

    Returns:
        [N, F, 2] float64.
    """
    seen = ~np.isnan(x[..., 0])  # [F, N]
    out = np.empty((x.shape[1], *formation.reference.shape))
    for column in range(x.shape[1]):
        others = seen.copy()
        others[:, column] = False
        out[column] = _update(x, others, formation.assignment, formation.slots, rate, fit_slots=False)[0]
    return out


def fit_template(x: np.ndarray, rate: float, iterations: int = 10,
                 slots: np.ndarray | None = None) -> Formation:
    """The identity template: each column i in slot i, so slots are the columns' mean
    team-relative positions (it reads the identities; a reference, not a method).

    Args:
        x: [F, N, 2] positions, NaN where unseen.
        rate: frames per second.
        iterations: reference / slot updates.
        slots: [N, 2] given slots (a training half's template on a test half): only the
            reference is fitted.

    Returns:
        A Formation whose `assignment` is the identity where seen.
    """
    seen = ~np.isnan(x[..., 0])
    f, n = seen.shape
    assignment = np.where(seen, np.arange(n)[None, :], -1)
    count = seen.sum(1)
    mean = np.where(seen[..., None], x, 0.0).sum(1) / np.maximum(count, 1)[:, None]
    reference = causal_reference(mean, count.astype(np.float64), rate)
    fit_slots = slots is None
    if slots is None:
        slots = np.zeros((n, 2))
        rel = x - reference[:, None, :]
        for j in range(n):
            slots[j] = np.nanmean(rel[:, j], axis=0) if seen[:, j].any() else 0.0
        slots -= slots.mean(0)
    slots = np.asarray(slots, dtype=np.float64)
    for _ in range(iterations):
        reference, slots = _update(x, seen, assignment, slots, rate, fit_slots)
    return Formation(slots=slots, reference=reference, assignment=assignment,
                     objective=_objective(x, seen, assignment, reference, slots))

