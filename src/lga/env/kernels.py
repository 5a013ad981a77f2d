"""The compiled step of `NavEnv` on the CPU (numba): `lga.env.physics.step`, one call per step.

`step_kernel` does a whole step of B episodes, float32 or float64, on arrays in the public
layout [B, N, ...]. The episodes go through in tiles of `tile_size` episodes; a tile's state is
first copied batch-last, into rows of one coordinate of one agent over the tile's episodes, so
that the loops over agent pairs run along contiguous rows and vectorise, and the tile's scratch
stays in cache. The arithmetic is the reference's, with two differences that change results
only within float rounding (tests/test_env_backends.py bounds the difference):

- the contact forces are added to the action force pair by pair in increasing pair order (for
  each agent that is increasing j, mpe2's order), not summed apart first;
- softplus(x) = log1p(exp(x)) is taken as 0 where x < SOFTPLUS_ZERO_BELOW, where exp(x)
  underflows and the reference's value is 0 or subnormal: so exp and log1p, which do not
  vectorise, run only for the pairs within 2 r + 0.104 (float32) or 2 r + 0.746 (float64) of each other.

Pairs p = 0 .. P-1 are the unordered agent pairs (i, j), i < j, in row-major order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Indices of the constants in `params` (the state's dtype).
SENSITIVITY, MARGIN, FORCE, DT, KEEP, MASS, TWO_R, PENALTY, ZERO_BELOW = range(9)

# softplus(x) = log1p(exp(x)) is 0 or subnormal below these (exp underflows).
SOFTPLUS_ZERO_BELOW = {np.dtype(np.float32): -104.0, np.dtype(np.float64): -746.0}

kernel = njit(cache=True, error_model="numpy")  # numpy semantics: x / 0 is inf or nan, no raise
inline = njit(cache=True, error_model="numpy", inline="always")


def tile_size(n_agents: int, batch_size: int, budget: int = 1 << 16) -> int:
    """Episodes per tile: about `budget` scratch elements (8 N + 3 P per episode), so a tile's
    rows stay in L2; a multiple of 16 in [16, 1024], or B where B is smaller.
    """
    pairs = n_agents * (n_agents - 1) // 2
    tile = budget // (8 * n_agents + 3 * pairs) // 16 * 16
    return int(min(max(tile, 16), 1024, max(batch_size, 1)))


@inline
def _observe(pos: np.ndarray, vel: np.ndarray, obs: np.ndarray) -> None:
    """o_i = (v_i, p_i, p_j - p_i for j != i in increasing j) of one episode: pos, vel [N, 2]
    -> obs [N, D].
    """
    n = pos.shape[0]
    for i in range(n):
        o = obs[i]
        xi, yi = pos[i, 0], pos[i, 1]
        o[0], o[1], o[2], o[3] = vel[i, 0], vel[i, 1], xi, yi
        for j in range(i):
            o[4 + 2 * j] = pos[j, 0] - xi
            o[5 + 2 * j] = pos[j, 1] - yi
        for j in range(i + 1, n):
            o[2 + 2 * j] = pos[j, 0] - xi
            o[3 + 2 * j] = pos[j, 1] - yi


@kernel
def observe_kernel(pos: np.ndarray, vel: np.ndarray, obs_out: np.ndarray) -> None:
    """`lga.env.physics.observe`: pos, vel [B, N, 2] -> obs_out [B, N, D] (written)."""
    for b in range(pos.shape[0]):
        _observe(pos[b], vel[b], obs_out[b])


@inline
def _softplus(x: float, zero_below: float, zero: float) -> float:
    """log(1 + e^x), as max(x, 0) + log1p(exp(-|x|)); `zero` (0 in x's type) below `zero_below`."""
    if x < zero_below:
        return zero
    return max(x, zero) + math.log1p(math.exp(-abs(x)))


@kernel
def step_kernel(pos: np.ndarray, vel: np.ndarray, action: np.ndarray, goals: np.ndarray,
                assignment: np.ndarray, params: np.ndarray, tile: int, pos_out: np.ndarray,
                vel_out: np.ndarray, act_out: np.ndarray, obs_out: np.ndarray,
                reward_out: np.ndarray, hits_out: np.ndarray) -> None:
    """One step of B episodes (`lga.env.physics.step`); every output is written.

    Args:
        pos: [B, N, 2] p^t.
        vel: [B, N, 2] v^t.
        action: [B, N, 2] force commands, clipped here to [-1, 1].
        goals: [B, K, 2] G.
        assignment: [B, N] int64 z.
        params: [9] the constants at SENSITIVITY .. ZERO_BELOW, in the state's dtype.
        tile: episodes per tile (`tile_size`).
        pos_out: [B, N, 2] p^{t+1}.
        vel_out: [B, N, 2] v^{t+1}.
        act_out: [B, N, 2] the clipped action.
        obs_out: [B, N, D] o^{t+1}.
        reward_out: [B, N] -|p_i^{t+1} - G_{z_i}| - penalty * contacts.
        hits_out: [B, N] int64 contacts: other agents within 2 r.
    """
    bsz, n = pos.shape[0], pos.shape[1]
    pairs = n * (n - 1) // 2
    ft = pos.dtype
    one = np.ones(1, ft)[0]
    zero = one - one
    sens, margin, force_c, dt = params[SENSITIVITY], params[MARGIN], params[FORCE], params[DT]
    keep, mass, two_r, penalty = params[KEEP], params[MASS], params[TWO_R], params[PENALTY]
    zero_below = params[ZERO_BELOW]
    x, y = np.empty((n, tile), ft), np.empty((n, tile), ft)  # the tile's state, batch-last
    vx, vy = np.empty((n, tile), ft), np.empty((n, tile), ft)
    fx, fy = np.empty((n, tile), ft), np.empty((n, tile), ft)  # the force on each agent
    hits = np.empty((n, tile), ft)
    dist, soft = np.empty((max(pairs, 1), tile), ft), np.empty((max(pairs, 1), tile), ft)
    for b0 in range(0, bsz, tile):
        nb = min(tile, bsz - b0)
        # Load the tile; the force starts as the action force (mpe2's apply_action_force).
        for t in range(nb):
            for i in range(n):
                b = b0 + t
                ax = min(max(action[b, i, 0], -one), one)
                ay = min(max(action[b, i, 1], -one), one)
                act_out[b, i, 0], act_out[b, i, 1] = ax, ay
                fx[i, t], fy[i, t] = ax * sens, ay * sens
                x[i, t], y[i, t] = pos[b, i, 0], pos[b, i, 1]
                vx[i, t], vy[i, t] = vel[b, i, 0], vel[b, i, 1]
        # Contact forces (mpe2's apply_environment_force): the distance and softplus argument of
        # every pair, softplus apart (it branches), then the forces, equal and opposite.
        p = 0
        for i in range(n):
            for j in range(i + 1, n):
                d, s = dist[p], soft[p]
                for t in range(nb):
                    dx, dy = x[i, t] - x[j, t], y[i, t] - y[j, t]
                    d[t] = np.sqrt(dx * dx + dy * dy)
                    s[t] = -(d[t] - two_r) / margin
                for t in range(nb):
                    s[t] = _softplus(s[t], zero_below, zero)
                p += 1
        p = 0
        for i in range(n):
            for j in range(i + 1, n):
                d, s = dist[p], soft[p]
                for t in range(nb):
                    pen = s[t] * margin
                    gx = force_c * (x[i, t] - x[j, t]) / d[t] * pen
                    gy = force_c * (y[i, t] - y[j, t]) / d[t] * pen
                    fx[i, t] += gx
                    fy[i, t] += gy
                    fx[j, t] -= gx
                    fy[j, t] -= gy
                p += 1
        # mpe2's integrate_state: the position moves with the previous velocity.
        for i in range(n):
            for t in range(nb):
                x[i, t] += vx[i, t] * dt
                y[i, t] += vy[i, t] * dt
                vx[i, t] = vx[i, t] * keep + (fx[i, t] / mass) * dt
                vy[i, t] = vy[i, t] * keep + (fy[i, t] / mass) * dt
                hits[i, t] = zero
        # What the new state shows: contacts, reward, observation.
        for i in range(n):
            for j in range(i + 1, n):
                for t in range(nb):
                    dx, dy = x[i, t] - x[j, t], y[i, t] - y[j, t]
                    close = one if np.sqrt(dx * dx + dy * dy) < two_r else zero
                    hits[i, t] += close
                    hits[j, t] += close
        for t in range(nb):
            b = b0 + t
            for i in range(n):
                pos_out[b, i, 0], pos_out[b, i, 1] = x[i, t], y[i, t]
                vel_out[b, i, 0], vel_out[b, i, 1] = vx[i, t], vy[i, t]
                g = assignment[b, i]
                gx, gy = x[i, t] - goals[b, g, 0], y[i, t] - goals[b, g, 1]
                reward_out[b, i] = -np.sqrt(gx * gx + gy * gy) - penalty * hits[i, t]
                hits_out[b, i] = np.int64(hits[i, t])
            _observe(pos_out[b], vel_out[b], obs_out[b])
