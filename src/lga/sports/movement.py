"""Held-out movement prediction on tracking data: next-step error and NLL, and open-loop ghost
rollouts.

Next step: at every observed agent-step of the test data, a method predicts the displacement
from the observation and goal weights that never read that action (lga: the chain's filtered
prediction, FormationLGA.filtered; bc: its random map per episode; the oracle: the column's own
role slot). The prediction is the weights' mixture mean; the NLL is the mixture's under the
decoder's own Gaussians where it was trained by likelihood (lga), and a Gaussian with the
training residuals' per-axis variance where it was trained by squared error (bc, oracle,
constant velocity).

Ghost rollouts (Le et al. 2017's "ghosting"): from a start step, one player's own position and
velocity are rolled out open loop with the method's mean action for 2, 4 or 8 s, everything else
(team-mates, opponents, ball) replayed from the data, and the team reference and so the goals
refitted without the rolled-out player (`reference_without`: the reference averages the players
seen, so the replayed one would carry the real player's path into his own ghost's goals). The
action is the mixture mean under the goal weights the method predicts for each rollout step:
those at the start, carried forward by the chain's switch rate (after j steps a player is still
in his start slot with probability (1 - eps)^j, else in one drawn from the chain's jump, uniform
over the slots per player), so a method is not made to hold a slot it would itself expect the
player to leave. The error is the average displacement over the rollout's frames where the real
player is seen. Constant velocity extrapolates the start velocity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lga.data.dataset import Demonstrations
from lga.models import GaussianPolicy, Inputs
from lga.sports.importer import TeamFrames, observe

HORIZONS = (2.0, 4.0, 8.0)  # seconds of the rollouts reported


@dataclass(frozen=True)
class StepScores:
    """Per observed agent-step of a test set."""

    error: np.ndarray  # [R] |a - prediction| in metres
    nll: np.ndarray  # [R] nats (2-D)
    episode: np.ndarray  # [R] episode index (for clustered CIs)


def _rows(demos: Demonstrations) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    assert demos.present is not None and demos.positions is not None
    present = demos.present  # [M, H, N]
    idx = np.nonzero(present)
    obs = demos.step_observations()[idx]  # [R, D]
    pos = demos.step_positions()
    assert pos is not None
    return idx, obs, pos[idx], demos.step_goals()[idx[0], idx[1]], demos.actions[idx]


def residual_variance(prediction: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Per-axis mean squared residual [A] (the Gaussian of squared-error models)."""
    return np.maximum(((actions - prediction) ** 2).mean(0), 1e-6)


def _gaussian_nll(a: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    return 0.5 * (((a - mean) ** 2) / var + np.log(2 * np.pi * var)).sum(-1)


@torch.no_grad()
def model_step_predictions(model: GaussianPolicy, demos: Demonstrations, weights: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mixture mean [R, 2], mixture log-likelihood [R] under the decoder, actions [R, 2]) at the
    observed agent-steps, from goal weights [M, H, N, K].
    """
    idx, obs, pos, goals, act = _rows(demos)
    w = torch.from_numpy(weights[idx]).double()  # [R, K]
    r, k = w.shape
    o = torch.from_numpy(obs).float().repeat_interleave(k, 0)
    g = torch.from_numpy(goals - pos[:, None, :]).float().reshape(r * k, -1)
    a = torch.from_numpy(act).float()
    x = Inputs(o, None, g)
    mean = model.mean_action(x).double().view(r, k, -1)  # [R, K, 2]
    log_p = model.log_prob(x, a.repeat_interleave(k, 0)).double().view(r, k)
    mix = (w[..., None] * mean).sum(1)
    log_mix = torch.logsumexp(log_p + torch.log(w.clamp_min(1e-300)), 1)
    return mix.numpy(), log_mix.numpy(), act.astype(np.float64)


def step_scores(prediction: np.ndarray, actions: np.ndarray, episode: np.ndarray,
                log_lik: np.ndarray | None = None, variance: np.ndarray | None = None) -> StepScores:
    """Errors and NLLs of predictions [R, 2]: the model's own log_lik, or a Gaussian of `variance`."""
    error = np.sqrt(((actions - prediction) ** 2).sum(-1))
    if log_lik is not None:
        nll = -log_lik
    else:
        assert variance is not None
        nll = _gaussian_nll(actions, prediction, variance)
    return StepScores(error=error, nll=nll, episode=episode)


def constant_velocity(demos: Demonstrations) -> np.ndarray:
    """The velocity into each observed agent-step as its predicted displacement  [R, 2]."""
    _, obs, _, _, _ = _rows(demos)
    return obs[:, 2:4].astype(np.float64)


def episodes_of_rows(demos: Demonstrations) -> np.ndarray:
    """The episode of each observed agent-step  [R]."""
    assert demos.present is not None
    return np.nonzero(demos.present)[0]


@dataclass(frozen=True)
class Starts:
    """Rollout starts: (test episode, step) pairs mapped to frames of the test half."""

    episode: np.ndarray  # [S]
    step: np.ndarray  # [S]
    frame: np.ndarray  # [S] index into TeamFrames


def rollout_starts(demos: Demonstrations, frames: TeamFrames, every: int) -> Starts:
    """Every `every`-th step of each test episode as a start."""
    first = np.asarray(demos.metadata["sports"]["episode_frames"]) - frames.frames[0]  # [M]
    steps = np.arange(0, demos.horizon, every)
    ep = np.repeat(np.arange(demos.n_episodes), len(steps))
    st = np.tile(steps, demos.n_episodes)
    return Starts(episode=ep, step=st, frame=first[ep] + st)


@torch.no_grad()
def ghost_rollouts(frames: TeamFrames, reference: np.ndarray, slots: np.ndarray, starts: Starts,
                   weights: np.ndarray | None, model: GaussianPolicy | None, steps: int,
                   switch_rate: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop rollouts of each column from each start  (paths [S, N, steps, 2], real [S, N,
    steps, 2] with NaN where the real player is unseen or the period ends).

    Args:
        frames: the test half (positions, team-mates, opponents, ball, periods).
        reference: [N, F, 2] the team reference each column's ghost reads (refitted without
            that player: `reference_without`).
        slots: [K, 2] the slots' offsets from the reference (goal k of column i at frame t:
            reference[i, t] + slots[k]).
        starts: S start frames.
        weights: [S, N, K] each rolled-out player's goal weights at the start (None with model
            None).
        model: the decoder, or None for constant velocity.
        steps: rollout steps.
        switch_rate: the chain's eps per step, which carries the weights forward (0: held).

    Returns:
        (rolled-out positions, the real positions) at frames start + 1 .. start + steps; rows
        whose start is unseen (or has no velocity) are NaN.
    """
    x, f = frames.x, frames.x.shape[0]
    s_count, n = len(starts.frame), x.shape[1]
    t0 = starts.frame
    velocity = np.full_like(x, np.nan)
    velocity[1:] = x[1:] - x[:-1]
    pos = x[t0].reshape(s_count * n, 2)  # [B, 2]
    vel = velocity[t0].reshape(s_count * n, 2)
    column = np.tile(np.arange(n), s_count)  # [B]
    start = np.repeat(t0, n)
    period = frames.period
    paths = np.full((s_count * n, steps, 2), np.nan)
    real = np.full((s_count * n, steps, 2), np.nan)
    team_velocity = np.zeros_like(reference)  # [N, F, 2]
    team_velocity[:, 1:] = np.diff(reference, axis=1)
    rows = np.arange(s_count * n)
    k = len(slots)
    start_weights = None if weights is None else weights.reshape(s_count * n, k)
    for j in range(steps):
        t = np.minimum(start + j, f - 1)
        t_next = np.minimum(start + j + 1, f - 1)
        alive = (start + j + 1 < f) & (period[t_next] == period[start])
        if model is None:
            action = vel
        else:
            assert start_weights is not None
            mates = x[t].copy()  # [B, N, 2]: the others as they were, the player himself left out
            mates[rows, column] = np.nan
            obs = observe(pos[:, None], np.nan_to_num(vel)[:, None], reference[column, t],
                          team_velocity[column, t], mates, frames.opponents[t], frames.ball[t],
                          mates_include_self=False)[:, 0]
            stay = (1.0 - switch_rate) ** j
            w = stay * start_weights + (1.0 - stay) / k  # [B, K]
            goal = reference[column, t][:, None, :] + slots[None] - pos[:, None, :]  # [B, K, 2]
            o = torch.from_numpy(obs).float().repeat_interleave(k, 0)
            mean = model.mean_action(Inputs(o, None, torch.from_numpy(goal.reshape(-1, 2)).float()))
            action = (w[..., None] * mean.double().numpy().reshape(-1, k, 2)).sum(1)
        pos = pos + action
        vel = action
        paths[:, j] = np.where(alive[:, None], pos, np.nan)
        real[:, j] = np.where(alive[:, None], x[t_next, column], np.nan)
    shape = (s_count, n, steps, 2)
    return paths.reshape(shape), real.reshape(shape)


def average_displacement(paths: np.ndarray, real: np.ndarray, steps: int) -> np.ndarray:
    """Mean |path - real| over the first `steps` frames where both exist  [S, N] (NaN: none)."""
    d = np.sqrt(((paths[:, :, :steps] - real[:, :, :steps]) ** 2).sum(-1))  # [S, N, steps]
    ok = np.isfinite(d)
    total = np.where(ok, d, 0.0).sum(-1)
    count = ok.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def paired_ci(a: np.ndarray, b: np.ndarray, cluster: np.ndarray, seed: int = 0,
              draws: int = 2000) -> tuple[float, float, float]:
    """Mean of a - b and its 95 % bootstrap interval, resampling clusters (episodes).

    Args:
        a: [R] scores of one method.
        b: [R] the other's on the same rows.
        cluster: [R] cluster ids.
        seed: the bootstrap's seed.
        draws: bootstrap resamples.

    Returns:
        (mean difference, low, high).
    """
    ok = np.isfinite(a) & np.isfinite(b)
    diff, cl = (a - b)[ok], cluster[ok]
    ids, inverse = np.unique(cl, return_inverse=True)
    sums = np.bincount(inverse, weights=diff, minlength=len(ids))
    counts = np.bincount(inverse, minlength=len(ids)).astype(np.float64)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(ids), size=(draws, len(ids)))
    boot = sums[pick].sum(1) / counts[pick].sum(1)
    low, high = np.percentile(boot, [2.5, 97.5])
    return float(diff.mean()), float(low), float(high)
