"""Fused CPU kernels of `NavEnv` (numba): two compiled passes per step instead of ~70 torch ops.

A step is `force_kernel` (contact forces, integration, the new squared pair distances), then
torch's sqrt of those, then `finish_kernel` (contacts, reward, observation and the next step's
softplus argument), then torch's softplus (`logaddexp`). Between steps the state is also kept
batch-last, as rows of B values, in `state` arrays [4, N, B] = (x, y, v_x, v_y), so the pair
and integration loops run over contiguous rows and vectorise; the [B, N, ...] public tensors are
written once per step (read only when the state was replaced from outside). Public (x, y) pairs
are moved as single complex words (`xy_words`): pure data movement, bit exact.

Bit-exactness. Every value is computed with the very float operations, in the same order and
precision, as the torch formulation in `lga.env.navenv` (+ - * / are IEEE-exact, no fast-math, no
contraction); the distance to the goal uses the fused multiply-add that torch's
`linalg.vector_norm` applies over a last dimension of size 2. The two operations whose torch
results are not correctly rounded stay in torch, on [P, B] buffers laid out as the torch
formulation lays them out: `torch.sqrt` of the squared pair distances (MKL's vsSqrt: within one
ulp, deterministic) and `torch.logaddexp` (SLEEF in the vectorised part of the loop, libm in its
tail). So the kernels give the torch implementation's results bit for bit (tests/test_env.py).

Pairs p = 0 .. P-1 are the unordered agent pairs (i, j), i < j, in `torch.triu_indices` order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast

import numpy as np
from numba import njit
from numba.core import types
from numba.extending import intrinsic


def tile_size(n_agents: int, batch_size: int, budget: int = 131072) -> int:
    """Episodes per tile: the scratch rows of a tile (about 4 P + 6 N of them) stay in L2, and a
    tile is long enough that the per-tile overhead (row views) is paid rarely.

    Args:
        n_agents: N (P = N (N-1) / 2 pairs).
        batch_size: B; a tile is never longer than the batch.
        budget: scratch elements a tile may use.

    Returns:
        Episodes per tile: a multiple of 16 in [64, 4096], or B where B is smaller.
    """
    pairs = max(n_agents * (n_agents - 1) // 2, 1)
    tile = budget // (4 * pairs + 6 * n_agents)
    return int(min(max(tile // 16 * 16, 64), 4096, max(batch_size, 1)))

X, Y, VX, VY = range(4)  # rows of a batch-last state [4, N, B]
# Indices of the kernels' constants in `params` (the state's dtype).
SENSITIVITY, MARGIN, FORCE, DT, KEEP, MASS, TWO_R, PENALTY = range(8)

kernel = njit(cache=True, error_model="numpy")  # numpy semantics: x / 0 is inf or nan, no raise
inline = njit(cache=True, error_model="numpy", inline="always")


def xy_words(a: np.ndarray) -> np.ndarray:
    """A float array [..., 2] (C-contiguous) viewed as complex words [...], one per (x, y).

    Args:
        a: float32 or float64 [..., 2], C-contiguous in its last dimension.

    Returns:
        A complex64 / complex128 view [...] (no copy): writing it writes `a`.
    """
    word = np.complex64 if a.dtype == np.float32 else np.complex128
    return a.view(word).reshape(a.shape[:-1])


@intrinsic
def _fma_intrinsic(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """fma(a, b, c) = a * b + c rounded once (LLVM's llvm.fma), for three floats of one type."""
    if not (isinstance(a, types.Float) and a == b == c):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.fma(*args)

    return a(a, b, c), codegen


_fma = cast(Callable[[Any, Any, Any], Any], _fma_intrinsic)  # called inside kernels only


@inline
def _pair(i: int, j: int, n: int) -> int:
    """Index of the pair (i, j), i < j, in triu order."""
    return i * n - (i * (i + 1)) // 2 + (j - i - 1)


@kernel
def load_state_kernel(pos: np.ndarray, vel: np.ndarray, state: np.ndarray) -> None:
    """The public state pos, vel [B, N] (xy words) into the batch-last state [4, N, B].

    Args:
        pos: [B, N] complex (x, y) words of the positions.
        vel: [B, N] complex (v_x, v_y) words of the velocities.
        state: [4, N, B] float, written: rows X, Y, VX, VY.
    """
    for i in range(pos.shape[1]):
        p, v = pos[:, i], vel[:, i]
        x, y, vx, vy = state[X, i], state[Y, i], state[VX, i], state[VY, i]
        for b in range(pos.shape[0]):
            x[b] = p[b].real
            y[b] = p[b].imag
            vx[b] = v[b].real
            vy[b] = v[b].imag


@kernel
def squared_distance_kernel(state: np.ndarray, sq_out: np.ndarray) -> None:
    """dx^2 + dy^2, dx = p_i - p_j, of every pair into sq_out [P, B] (mpe2's form of |d|^2).

    Args:
        state: [4, N, B] batch-last state (only X, Y are read).
        sq_out: [P, B] written, pairs i < j in triu order.
    """
    n = state.shape[1]
    p = 0
    for i in range(n):
        for j in range(i + 1, n):
            xi, yi, xj, yj, sq = state[X, i], state[Y, i], state[X, j], state[Y, j], sq_out[p]
            for b in range(sq.shape[0]):
                dx = xi[b] - xj[b]
                dy = yi[b] - yj[b]
                sq[b] = dx * dx + dy * dy
            p += 1


@kernel
def contact_kernel(dist: np.ndarray, params: np.ndarray, x_out: np.ndarray,
                   hits_out: np.ndarray) -> None:
    """From pair distances dist [P, B]: the softplus argument x = (2 r - d) / margin into
    x_out [P, B] and the contact counts (d < 2 r) of each agent into hits_out [B, N].

    Args:
        dist: [P, B] pair distances d.
        params: [8] the constants at SENSITIVITY .. PENALTY (sensitivity, contact margin,
            contact force, dt, 1 - damping, mass, 2 r, collision penalty), the state's dtype.
        x_out: [P, B] written.
        hits_out: [B, N] int64, overwritten with the counts.
    """
    n = hits_out.shape[1]
    two_r, margin = params[TWO_R], params[MARGIN]
    hits_out[:] = 0
    p = 0
    for i in range(n):
        for j in range(i + 1, n):
            d, x, hi, hj = dist[p], x_out[p], hits_out[:, i], hits_out[:, j]
            for b in range(d.shape[0]):
                x[b] = (two_r - d[b]) / margin
                close = np.int64(d[b] < two_r)
                hi[b] += close
                hj[b] += close
            p += 1


@inline
def _force(state: np.ndarray, action: np.ndarray, dist: np.ndarray, softplus: np.ndarray,
           params: np.ndarray, tile: int, state_out: np.ndarray, pos_out: np.ndarray,
           vel_out: np.ndarray, act_out: np.ndarray, sq_out: np.ndarray) -> None:
    """The physics of one mpe2 step of B episodes (the torch formulation in `lga.env.navenv`).

    state [4, N, B]; action [B, N, 2]; dist [P, B] pair distances and softplus [P, B] =
    softplus of (2 r - dist) / margin, both of the state's positions. Writes the new state into
    state_out [4, N, B] and pos_out, vel_out [B, N] (xy words), the clipped action into act_out
    [B, N] (xy words) and the squared pair distances of the new positions into sq_out [P, B]
    (which may be dist: a tile reads its distances before it writes its squares); in tiles of
    `tile` episodes.
    """
    n, bsz = state.shape[1], state.shape[2]
    dt = state.dtype
    one = np.ones(1, dt)[0]
    lo = -one
    sens, margin, force_c = params[SENSITIVITY], params[MARGIN], params[FORCE]
    step_dt, keep, mass = params[DT], params[KEEP], params[MASS]
    m = max(n * (n - 1) // 2, 1)
    fpx = np.empty((m, tile), dt)  # pair forces on the pair's first agent
    fpy = np.empty((m, tile), dt)
    fx = np.empty((n, tile), dt)  # contact force on each agent
    fy = np.empty((n, tile), dt)
    ux = np.empty((n, tile), dt)  # clipped action
    uy = np.empty((n, tile), dt)
    for b0 in range(0, bsz, tile):
        nb = min(tile, bsz - b0)
        b1 = b0 + nb
        for i in range(n):
            src, dst, uxi, uyi = action[b0:b1, i], act_out[b0:b1, i], ux[i], uy[i]
            for t in range(nb):
                ax = min(max(src[t, 0], lo), one)
                ay = min(max(src[t, 1], lo), one)
                dst[t] = complex(ax, ay)
                uxi[t] = ax
                uyi[t] = ay
        # mpe2 World.apply_environment_force: the force on i from j is
        # ((c (p_i - p_j)) / d) * (softplus((2 r - d) / k) k); equal and opposite on j.
        p = 0
        for i in range(n):
            xi, yi = state[X, i, b0:b1], state[Y, i, b0:b1]
            for j in range(i + 1, n):
                xj, yj = state[X, j, b0:b1], state[Y, j, b0:b1]
                sp, d, gx, gy = softplus[p, b0:b1], dist[p, b0:b1], fpx[p], fpy[p]
                for t in range(nb):
                    pen = sp[t] * margin
                    gx[t] = ((force_c * (xi[t] - xj[t])) / d[t]) * pen
                    gy[t] = ((force_c * (yi[t] - yj[t])) / d[t]) * pen
                p += 1
        # The contact force on i, summed over the other agents in increasing j (mpe2's order),
        # starting from the first term.
        for i in range(n):
            ax, ay = fx[i], fy[i]
            first = True
            for j in range(n):
                if j == i:
                    continue
                q = _pair(i, j, n) if i < j else _pair(j, i, n)
                gx, gy = fpx[q], fpy[q]
                if first and i < j:
                    for t in range(nb):
                        ax[t] = gx[t]
                        ay[t] = gy[t]
                elif first:
                    for t in range(nb):
                        ax[t] = -gx[t]
                        ay[t] = -gy[t]
                elif i < j:
                    for t in range(nb):
                        ax[t] = ax[t] + gx[t]
                        ay[t] = ay[t] + gy[t]
                else:
                    for t in range(nb):
                        ax[t] = ax[t] - gx[t]
                        ay[t] = ay[t] - gy[t]
                first = False
        # mpe2 World.integrate_state: the position moves with the previous velocity.
        for i in range(n):
            x, y, vx, vy = state[X, i, b0:b1], state[Y, i, b0:b1], state[VX, i, b0:b1], state[VY, i, b0:b1]
            nx, ny, nvx, nvy = (state_out[X, i, b0:b1], state_out[Y, i, b0:b1],
                                state_out[VX, i, b0:b1], state_out[VY, i, b0:b1])
            uxi, uyi, fxi, fyi = ux[i], uy[i], fx[i], fy[i]
            for t in range(nb):
                nx[t] = x[t] + vx[t] * step_dt
                ny[t] = y[t] + vy[t] * step_dt
                nvx[t] = vx[t] * keep + (((uxi[t] * sens) + fxi[t]) / mass) * step_dt
                nvy[t] = vy[t] * keep + (((uyi[t] * sens) + fyi[t]) / mass) * step_dt
            pw, vw = pos_out[b0:b1, i], vel_out[b0:b1, i]
            for t in range(nb):
                pw[t] = complex(nx[t], ny[t])
                vw[t] = complex(nvx[t], nvy[t])
        p = 0
        for i in range(n):
            xi, yi = state_out[X, i, b0:b1], state_out[Y, i, b0:b1]
            for j in range(i + 1, n):
                xj, yj, sq = state_out[X, j, b0:b1], state_out[Y, j, b0:b1], sq_out[p, b0:b1]
                for t in range(nb):
                    dx = xi[t] - xj[t]
                    dy = yi[t] - yj[t]
                    sq[t] = dx * dx + dy * dy
                p += 1


@inline
def _finish(state: np.ndarray, dist: np.ndarray, goals: np.ndarray, assignment: np.ndarray,
            params: np.ndarray, tile: int, with_reward: bool, obs_out: np.ndarray,
            reward_out: np.ndarray, hits_out: np.ndarray, x_out: np.ndarray) -> None:
    """What a state shows: observation, contacts, reward and the next softplus argument.

    state [4, N, B] and its pair distances dist [P, B]; goals [B, K] (xy words); assignment
    [B, N]. Writes obs_out [B, N, D / 2] (xy words) with o_i = (v_i, p_i, p_j - p_i for j != i
    in increasing j), hits_out [B, N] (agents within 2 r), x_out [P, B] = (2 r - d) / margin
    and, if with_reward, reward_out [B, N] = -|p_i - G_{z_i}| - penalty * hits; in tiles of
    `tile` episodes.
    """
    n, bsz = state.shape[1], state.shape[2]
    dt = state.dtype
    one = np.ones(1, dt)[0]
    zero = one - one
    two_r, margin, penalty = params[TWO_R], params[MARGIN], params[PENALTY]
    hits = np.empty((n, tile), dt)
    rew = np.empty((3, tile), dt)  # reward and the offset to the goal, one agent at a time
    for b0 in range(0, bsz, tile):
        nb = min(tile, bsz - b0)
        b1 = b0 + nb
        hits[:] = 0
        p = 0
        for i in range(n):
            for j in range(i + 1, n):
                d, x, hi, hj = dist[p, b0:b1], x_out[p, b0:b1], hits[i], hits[j]
                for t in range(nb):
                    x[t] = (two_r - d[t]) / margin
                    close = one if d[t] < two_r else zero
                    hi[t] += close
                    hj[t] += close
                p += 1
        for i in range(n):
            hi, h = hits[i], hits_out[b0:b1, i]
            if with_reward:  # the gather, then the arithmetic on contiguous rows
                xi, yi, z, r = state[X, i, b0:b1], state[Y, i, b0:b1], assignment[b0:b1, i], rew[0]
                gxr, gyr = rew[1], rew[2]
                for t in range(nb):
                    g = goals[b0 + t, z[t]]
                    gxr[t] = xi[t] - g.real
                    gyr[t] = yi[t] - g.imag
                for t in range(nb):
                    gx, gy = gxr[t], gyr[t]
                    r[t] = -np.sqrt(_fma(gy, gy, gx * gx)) - penalty * hi[t]
                ro = reward_out[b0:b1, i]
                for t in range(nb):
                    ro[t] = r[t]
                    h[t] = np.int64(hi[t])
            else:
                for t in range(nb):
                    h[t] = np.int64(hi[t])
        # For i < j the offset is held as p_i - p_j and negated: exactly the torch formulation,
        # down to the sign of a zero.
        for i in range(n):
            xi, yi = state[X, i, b0:b1], state[Y, i, b0:b1]
            vxi, vyi = state[VX, i, b0:b1], state[VY, i, b0:b1]
            o0, o1 = obs_out[b0:b1, i, 0], obs_out[b0:b1, i, 1]
            for t in range(nb):
                o0[t] = complex(vxi[t], vyi[t])
                o1[t] = complex(xi[t], yi[t])
            c = 2
            for j in range(n):
                if j == i:
                    continue
                xj, yj, oc = state[X, j, b0:b1], state[Y, j, b0:b1], obs_out[b0:b1, i, c]
                if j < i:
                    for t in range(nb):
                        oc[t] = complex(xj[t] - xi[t], yj[t] - yi[t])
                else:
                    for t in range(nb):
                        oc[t] = complex(-(xi[t] - xj[t]), -(yi[t] - yj[t]))
                c += 1



@kernel
def force_kernel(state: np.ndarray, action: np.ndarray, dist: np.ndarray, softplus: np.ndarray,
                 params: np.ndarray, tile: int, state_out: np.ndarray, pos_out: np.ndarray,
                 vel_out: np.ndarray, act_out: np.ndarray, sq_out: np.ndarray) -> None:
    """`_force` as a kernel (torch's sqrt of sq_out follows): contact forces, integration, and
    the squared pair distances of the new positions.

    Args:
        state: [4, N, B] the current batch-last state.
        action: [B, N, 2] force commands, clipped here to [-1, 1].
        dist: [P, B] pair distances of the current positions.
        softplus: [P, B] softplus((2 r - dist) / margin) of the current positions.
        params: [8] the constants at SENSITIVITY .. PENALTY (sensitivity, contact margin,
            contact force, dt, 1 - damping, mass, 2 r, collision penalty), the state's dtype.
        tile: episodes per tile (tile_size).
        state_out: [4, N, B] the new state, written (not `state`).
        pos_out: [B, N] xy words of the new positions, written.
        vel_out: [B, N] xy words of the new velocities, written.
        act_out: [B, N] xy words of the clipped action, written.
        sq_out: [P, B] squared pair distances of the new positions, written (may be `dist`).
    """
    _force(state, action, dist, softplus, params, tile, state_out, pos_out, vel_out, act_out, sq_out)


@kernel
def finish_kernel(state: np.ndarray, dist: np.ndarray, goals: np.ndarray,
                  assignment: np.ndarray, params: np.ndarray, tile: int, with_reward: bool,
                  obs_out: np.ndarray, reward_out: np.ndarray, hits_out: np.ndarray,
                  x_out: np.ndarray) -> None:
    """`_finish` as a kernel (torch's softplus of x_out follows): what a state shows.

    Args:
        state: [4, N, B] the batch-last state.
        dist: [P, B] its pair distances.
        goals: [B, K] xy words of G^t.
        assignment: [B, N] int64 z^t.
        params: [8] the constants at SENSITIVITY .. PENALTY (sensitivity, contact margin,
            contact force, dt, 1 - damping, mass, 2 r, collision penalty), the state's dtype.
        tile: episodes per tile (tile_size).
        with_reward: also write the reward (not at a reset, which has none).
        obs_out: [B, N, D / 2] xy words of the observation, written.
        reward_out: [B, N] -|p_i - G_{z_i}| - penalty * contacts, written if with_reward.
        hits_out: [B, N] int64 contact counts, written.
        x_out: [P, B] the next softplus argument (2 r - d) / margin, written.
    """
    _finish(state, dist, goals, assignment, params, tile, with_reward, obs_out, reward_out,
            hits_out, x_out)


# --- small batches: a whole step in one call --------------------------------------------------
#
# For a small [P, B] buffer the two torch operations can run inside the kernel with the very same
# results: torch's sqrt is MKL's vsSqrt / vdSqrt (high-accuracy mode), which libtorch exports
# and `mkl_sqrt` calls through its address; and torch's logaddexp computes every element of a
# buffer shorter than two SIMD vectors in its scalar loop, max(0, x) + log1p(exp(-|0 - x|)) with
# libm's functions, which numba calls too. `NavEnv` uses this path only below that length and
# after checking it against the torch path (`NavEnv._small_batch_ok`).

VML_MODE = 0x00000002 | 0x00140000 | 0x00000100  # VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE


def mkl_sqrt_address(dtype: np.dtype) -> int:
    """Address of MKL's vmsSqrt (float32) or vmdSqrt (float64) in libtorch, or 0 if absent.

    Args:
        dtype: float32 picks vmsSqrt, anything else vmdSqrt.

    Returns:
        The function's address, or 0 where libtorch_cpu.so cannot be loaded or lacks it.
    """
    import ctypes
    import os

    import torch

    path = os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so")
    try:
        fn = getattr(ctypes.CDLL(path), "vmsSqrt" if dtype == np.float32 else "vmdSqrt")
    except (OSError, AttributeError):
        return 0
    return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)


@intrinsic
def _vml_call(typingctx: Any, address: Any, n: Any, src: Any, dst: Any, mode: Any) -> Any:
    """Call the VML function at `address` as f(int32 n, void *src, void *dst, int64 mode)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        addr, count, a, r, m = args
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(32), i8p, i8p, ir.IntType(64)])
        fn = builder.inttoptr(addr, fnty.as_pointer())
        builder.call(fn, [builder.trunc(count, ir.IntType(32)), builder.inttoptr(a, i8p),
                          builder.inttoptr(r, i8p), m])
        return context.get_dummy_value()

    return types.void(types.int64, types.int64, types.uintp, types.uintp, types.int64), codegen


_vml = cast(Callable[[int, int, int, int, int], None], _vml_call)


@inline
def _sqrt_in_place(address: int, x: np.ndarray) -> None:
    """x = sqrt(x) with MKL's function at `address` (x C-contiguous)."""
    _vml(address, x.size, x.ctypes.data, x.ctypes.data, VML_MODE)


@inline
def _softplus_in_place(x: np.ndarray) -> None:
    """x = logaddexp(0, x) as torch's scalar loop computes it."""
    flat = x.reshape(-1)
    zero = np.zeros(1, x.dtype)[0]
    for k in range(flat.size):
        v = flat[k]
        flat[k] = max(zero, v) + math.log1p(math.exp(-abs(zero - v)))


@kernel
def small_step_kernel(state: np.ndarray, action: np.ndarray, dist: np.ndarray,
                      softplus: np.ndarray, params: np.ndarray, tile: int,
                      state_out: np.ndarray, pos_out: np.ndarray, vel_out: np.ndarray,
                      act_out: np.ndarray, goals: np.ndarray, assignment: np.ndarray,
                      obs_out: np.ndarray, reward_out: np.ndarray, hits_out: np.ndarray,
                      sqrt_address: int) -> None:
    """force_kernel, torch.sqrt, finish_kernel and torch.logaddexp of one step, in one call.

    Only for buffers below scalar_softplus_limit, where the scalar softplus is torch's.

    Args:
        state: [4, N, B] the current batch-last state.
        action: [B, N, 2] force commands, clipped here to [-1, 1].
        dist: [P, B] pair distances of the current positions; overwritten with the new ones.
        softplus: [P, B] softplus of the current positions' argument; overwritten with the new.
        params: [8] the constants at SENSITIVITY .. PENALTY (sensitivity, contact margin,
            contact force, dt, 1 - damping, mass, 2 r, collision penalty), the state's dtype.
        tile: episodes per tile.
        state_out: [4, N, B] the new state, written.
        pos_out: [B, N] xy words of the new positions, written.
        vel_out: [B, N] xy words of the new velocities, written.
        act_out: [B, N] xy words of the clipped action, written.
        goals: [B, K] xy words of G^t.
        assignment: [B, N] int64 z^t.
        obs_out: [B, N, D / 2] xy words of the new observation, written.
        reward_out: [B, N] the step's reward, written.
        hits_out: [B, N] int64 contact counts, written.
        sqrt_address: MKL's sqrt (mkl_sqrt_address), nonzero.
    """
    _force(state, action, dist, softplus, params, tile, state_out, pos_out, vel_out, act_out, dist)
    _sqrt_in_place(sqrt_address, dist)
    _finish(state_out, dist, goals, assignment, params, tile, True, obs_out, reward_out,
            hits_out, softplus)
    _softplus_in_place(softplus)


@kernel
def small_reset_kernel(pos: np.ndarray, vel: np.ndarray, state: np.ndarray, dist: np.ndarray,
                       softplus: np.ndarray, params: np.ndarray, tile: int, goals: np.ndarray,
                       assignment: np.ndarray, obs_out: np.ndarray, reward_out: np.ndarray,
                       hits_out: np.ndarray, sqrt_address: int) -> None:
    """What a new state shows (load_state_kernel, squared_distance_kernel, torch.sqrt,
    finish_kernel without reward, torch.logaddexp), in one call.

    Args:
        pos: [B, N] xy words of the positions.
        vel: [B, N] xy words of the velocities.
        state: [4, N, B] batch-last state, written.
        dist: [P, B] pair distances, written.
        softplus: [P, B] softplus of the next step's argument, written.
        params: [8] the constants at SENSITIVITY .. PENALTY (sensitivity, contact margin,
            contact force, dt, 1 - damping, mass, 2 r, collision penalty), the state's dtype.
        tile: episodes per tile.
        goals: [B, K] xy words of G^0.
        assignment: [B, N] int64 z^0.
        obs_out: [B, N, D / 2] xy words of the observation, written.
        reward_out: [B, N] not written (a reset has no reward).
        hits_out: [B, N] int64 contact counts, written.
        sqrt_address: MKL's sqrt (mkl_sqrt_address), nonzero.
    """
    load_state_kernel(pos, vel, state)
    squared_distance_kernel(state, dist)
    _sqrt_in_place(sqrt_address, dist)
    _finish(state, dist, goals, assignment, params, tile, False, obs_out, reward_out, hits_out,
            softplus)
    _softplus_in_place(softplus)


def scalar_softplus_limit(dtype: np.dtype) -> int:
    """Buffers shorter than this many elements go through torch's scalar loop whole (two SIMD
    vectors of the CPU capability torch dispatches to); 0 where unknown.

    Args:
        dtype: the buffer's float dtype.

    Returns:
        Elements in two SIMD vectors (AVX512: 32 float32 / 16 float64; AVX2: half that), 0 for
        any other capability.
    """
    import torch

    width = {"AVX512": 64, "AVX2": 32}.get(torch.backends.cpu.get_cpu_capability(), 0)
    return 2 * width // np.dtype(dtype).itemsize



@kernel
def scene_kernel(draws: np.ndarray, arena: float, pos_out: np.ndarray, goals_out: np.ndarray,
                 assignment_out: np.ndarray) -> bool:
    """A new scene from uniform draws [B (N + K) 2 + B K] (float64), as `NavEnv.reset`'s torch
    ops make it: starts and landmarks (2 u - 1) * arena cast to the state's dtype, and each
    episode's assignment = the first N of argsort(keys). False (nothing to trust) if two keys
    of an episode tie, where torch's unstable sort may order them either way.

    Args:
        draws: [B (N + K) 2 + B K] float64 uniforms: starts, landmarks, then sort keys.
        arena: the half-side of the arena.
        pos_out: [B, N, 2] starting positions, written.
        goals_out: [B, K, 2] landmarks, written.
        assignment_out: [B, N] int64 z^0, written.

    Returns:
        True when the outputs are torch's; False on a tie (the caller then uses torch).
    """
    bsz, n, k = pos_out.shape[0], pos_out.shape[1], goals_out.shape[1]
    two, one = np.float64(2.0), np.float64(1.0)
    m = 0
    for b in range(bsz):
        for i in range(n):
            for c in range(2):
                pos_out[b, i, c] = (draws[m] * two - one) * arena
                m += 1
    for b in range(bsz):
        for j in range(k):
            for c in range(2):
                goals_out[b, j, c] = (draws[m] * two - one) * arena
                m += 1
    order = np.empty(k, np.int64)
    for b in range(bsz):
        keys = draws[m + b * k:m + (b + 1) * k]
        for j in range(k):  # insertion sort of the indices by key
            order[j] = j
            q = j
            while q > 0 and keys[order[q - 1]] > keys[j]:
                order[q] = order[q - 1]
                q -= 1
            order[q] = j
        for j in range(1, k):
            if keys[order[j - 1]] == keys[order[j]]:
                return False
        for i in range(n):
            assignment_out[b, i] = order[i]
    return True



# --- softplus of the near pairs only -----------------------------------------------------------
#
# softplus(x) = logaddexp(0, x) is exactly +0 in torch for x below SOFTPLUS_ZERO_BELOW (exp
# underflows to 0 in SLEEF's vectorised loop and in libm's scalar one), that is for every pair
# further apart than 2 r + 0.104 (float32) or 2 r + 0.746 (float64), most of them. So torch
# need only see the others: `compact_kernel` gathers them and writes the zeros, torch computes
# the gathered ones in a buffer a whole number of SIMD vectors long (all in its vectorised
# loop, as they are in one call over the whole buffer), `scatter_kernel` puts them back.

SOFTPLUS_ZERO_BELOW = {np.dtype(np.float32): -104.0, np.dtype(np.float64): -746.0}


@kernel
def compact_kernel(x: np.ndarray, body: int, floor: float, values: np.ndarray,
                   index: np.ndarray) -> int:
    """Of the first `body` elements of x (C-contiguous): those at or above `floor` (or NaN) into
    values and their flat indices into index; the others set to +0, their softplus. Returns
    how many were gathered.

    Args:
        x: [P, B] softplus arguments, C-contiguous; elements below floor are set to 0 in place.
        body: how many leading elements to look at.
        floor: SOFTPLUS_ZERO_BELOW of x's dtype.
        values: at least `body` elements, written with the gathered values.
        index: at least `body` int64, written with their flat indices.

    Returns:
        The number gathered (the filled prefix of values and index).
    """
    flat = x.reshape(-1)
    zero = np.zeros(1, x.dtype)[0]
    count = 0
    for k in range(body):
        v = flat[k]
        if v < floor:
            flat[k] = zero
        else:
            values[count] = v
            index[count] = k
            count += 1
    return count


@kernel
def scatter_kernel(values: np.ndarray, index: np.ndarray, count: int, x: np.ndarray) -> None:
    """x.flat[index[i]] = values[i] for i < count.

    Args:
        values: the softplus values computed for the gathered elements.
        index: their flat indices in x (compact_kernel's).
        count: how many.
        x: the buffer (C-contiguous), written in place.
    """
    flat = x.reshape(-1)
    for i in range(count):
        flat[index[i]] = values[i]


def chunks(n_agents: int, obs_dim: int, batch_size: int, itemsize: int,
           budget: int = 8 << 20) -> list[tuple[int, int]]:
    """Episode ranges [lo, hi) that a step processes one after the other, each touching about
    `budget` bytes, so that its data stays in cache from one pass to the next. Only batches a
    multiple of 64 wide are split, into ranges that are too (see `NavEnv._softplus`); each range
    has its own buffers, so that no two rows of a range lie a large power of two apart in
    memory (which would map them onto the same cache sets).

    Args:
        n_agents: N.
        obs_dim: D.
        batch_size: B.
        itemsize: bytes per float of the state (4 or 8).
        budget: bytes a range should touch per pass.

    Returns:
        [(lo, hi), ...] covering 0..B in order: one range unless B is a multiple of 64 larger
        than the budget's width (at least 256 episodes), then ranges of a multiple of 64 each
        but the last.
    """
    pairs = max(n_agents * (n_agents - 1) // 2, 1)
    per_episode = itemsize * (n_agents * obs_dim + 8 * n_agents + 4 * pairs + 8 * n_agents) + 16 * n_agents
    width = max(budget // per_episode // 64 * 64, 256)
    if batch_size % 64 or batch_size <= width:
        return [(0, batch_size)]
    count = -(-batch_size // width)
    width = -(-batch_size // count // 64) * 64
    return [(lo, min(lo + width, batch_size)) for lo in range(0, batch_size, width)]
