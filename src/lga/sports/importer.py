"""One team of a match as `Demonstrations` (docs/real-match.md says what each array holds).

Agents are the team's N outfield role columns (lga.sports.tracks), steps the frames of the
grid, cut into episodes of H steps within a period. Everything is in the team's own frame: each
period rotated by 180 degrees where the team attacks -x (a rotation, never a mirror: a mirror
would swap left and right).

At step t, for a column whose player is seen at t - 1, t and t + 1:

- action a_i^t = x_i^{t+1} - x_i^t, the displacement in metres per step;
- observation o_i^t (OBS_LAYOUT): own position relative to the team reference r_t, own
  velocity x_i^t - x_i^{t-1}, the team's velocity r_t - r_{t-1}, the ball relative to the
  player and whether it is tracked, and the NEAREST team-mates and opponents seen at t relative
  to the player, each with a seen flag (sorted by distance, so no column order enters);
  positions in units of OBS_UNIT metres, velocities in metres per step;
- position p_i^t = x_i^t, so the decoder sees each goal as g - p_i.

Tracking jumps: a step whose displacement into or out of t implies more than `max_speed` m/s
is not a movement; that agent-step is masked like an unseen one. Every agent-step without
both displacements is masked (`present` False): its observation, action and position are zeros
and carry no evidence; no position is ever filled in. Goals are the K slots r_t + s_k of a
Formation (the proposer's or the identity template's). The hidden labels are the columns'
lineup roles: z_i^t = i, the index into metadata["sports"]["roles"] (evaluation only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.sports.formation import Formation
from lga.sports.tracks import MatchTracks, TeamTracks

MAX_SPEED = 12.0  # m/s: faster displacements are tracking jumps (sprinters peak near 10 m/s)
# Positions in an observation are in units of this many metres, so the decoder's inputs are of
# order one (velocities, in metres per step, already are); actions, positions and goals stay in metres.
OBS_UNIT = 10.0
NEAREST = 3  # team-mates and opponents in each observation
OBS_LAYOUT = (["rel_x", "rel_y", "vel_x", "vel_y", "team_vel_x", "team_vel_y", "ball_x", "ball_y",
               "ball_seen"]
              + [f"mate{j}_{c}" for j in range(NEAREST) for c in ("x", "y", "seen")]
              + [f"opp{j}_{c}" for j in range(NEAREST) for c in ("x", "y", "seen")])
LABELS = "lineup-roles"  # metadata["labels"]: z is a column's role, not a slot index


@dataclass(frozen=True)
class TeamFrames:
    """One team's frames of some periods in its own frame (attacking +x)."""

    x: np.ndarray  # [F, N, 2] the columns, NaN unseen
    mates: np.ndarray  # [F, N, 2] the same (the team-mates of each column)
    opponents: np.ndarray  # [F, N', 2] the other team's outfield columns, NaN unseen
    ball: np.ndarray  # [F, 2] NaN unseen
    period: np.ndarray  # [F]
    frames: np.ndarray  # [F] indices into the match's grid
    rate: float
    team: TeamTracks


def team_frames(match: MatchTracks, team: str, periods: tuple[int, ...] | None = None) -> TeamFrames:
    """The frames of `periods` (all by default) of one team, rotated to attack +x.

    Args:
        match: the match's tracks.
        team: "home", "away" or the team's name.
        periods: period ids to keep.

    Returns:
        TeamFrames.
    """
    own = match.team(team)
    other = match.opponent(own)
    keep = np.ones(len(match.period), dtype=bool) if periods is None else np.isin(match.period, periods)
    if not keep.any():
        raise InputError(f"--periods {periods}: the match has periods {sorted(set(match.period.tolist()))}")
    sign = own.attack[keep][:, None]  # [F, 1]: rotation by 180 degrees where it attacks -x
    x = own.positions[keep] * sign[..., None]
    return TeamFrames(x=x, mates=x, opponents=other.positions[keep] * sign[..., None],
                      ball=match.ball[keep] * sign, period=match.period[keep],
                      frames=np.flatnonzero(keep), rate=match.rate, team=own)


def _nearest(me: np.ndarray, others: np.ndarray, exclude_self: bool) -> np.ndarray:
    """[F, N, NEAREST * 3]: the nearest seen others relative to each player, with seen flags."""
    f, n, _ = me.shape
    rel = others[:, None, :, :] - me[:, :, None, :]  # [F, N, N', 2]
    dist = np.sqrt((rel ** 2).sum(-1))
    dist = np.where(np.isnan(dist), np.inf, dist)
    if exclude_self:
        idx = np.arange(n)
        dist[:, idx, idx] = np.inf
    order = np.argsort(dist, axis=-1, kind="stable")[..., :NEAREST]  # [F, N, NEAREST]
    near = np.take_along_axis(rel, order[..., None], axis=2)  # [F, N, NEAREST, 2]
    seen = np.isfinite(np.take_along_axis(dist, order, axis=2))
    near = np.where(seen[..., None], near, 0.0)
    return np.concatenate([near, seen[..., None].astype(np.float64)], -1).reshape(f, n, NEAREST * 3)


def observe(x: np.ndarray, velocity: np.ndarray, reference: np.ndarray, team_velocity: np.ndarray,
            mates: np.ndarray, opponents: np.ndarray, ball: np.ndarray,
            mates_include_self: bool = True) -> np.ndarray:
    """Observations in OBS_LAYOUT  [F, N, D] (rows of unseen players are meaningless: masked).

    Args:
        x: [F, N, 2] the players' positions.
        velocity: [F, N, 2] their displacement into each frame.
        reference: [F, 2] the team reference r_t.
        team_velocity: [F, 2] r_t - r_{t-1}.
        mates: [F, N, 2] the team's positions (NaN unseen), the players themselves included.
        opponents: [F, N', 2] NaN unseen.
        ball: [F, 2] NaN unseen.
        mates_include_self: column i of `mates` is player i himself (left out of his
            team-mates); False where `mates` holds only the others.

    Returns:
        [F, N, len(OBS_LAYOUT)] float64.
    """
    f, n, _ = x.shape
    ball_rel = ball[:, None, :] - x  # [F, N, 2]
    ball_seen = ~np.isnan(ball_rel[..., :1])
    unit = np.array([1 / OBS_UNIT, 1 / OBS_UNIT, 1.0])  # (x, y, seen) of each neighbour
    parts = [(x - reference[:, None, :]) / OBS_UNIT, velocity,
             np.broadcast_to(team_velocity[:, None, :], (f, n, 2)),
             np.where(ball_seen, ball_rel, 0.0) / OBS_UNIT, ball_seen.astype(np.float64),
             _nearest(x, mates, exclude_self=mates_include_self) * np.tile(unit, NEAREST),
             _nearest(x, opponents, exclude_self=False) * np.tile(unit, NEAREST)]
    return np.nan_to_num(np.concatenate(parts, -1), nan=0.0)


def movement(x: np.ndarray, rate: float, max_speed: float = MAX_SPEED) -> tuple[np.ndarray, np.ndarray,
                                                                                 np.ndarray]:
    """Velocity into each frame, displacement out of it, and which agent-steps have both
    without a tracking jump  ([F, N, 2], [F, N, 2], [F, N] bool).

    Args:
        x: [F, N, 2] positions, NaN unseen.
        rate: frames per second.
        max_speed: m/s above which a displacement is a tracking jump.

    Returns:
        (velocity, action, present); velocity and action are NaN where not defined.
    """
    step = np.full_like(x, np.nan)
    step[1:] = x[1:] - x[:-1]  # into frame t
    speed = np.sqrt((step ** 2).sum(-1)) * rate  # [F, N]
    ok = np.isfinite(speed) & (speed <= max_speed)
    velocity = np.where(ok[..., None], step, np.nan)
    action = np.full_like(x, np.nan)
    action[:-1] = velocity[1:]
    present = ok.copy()
    present[:-1] &= ok[1:]
    present[-1] = False
    return velocity, action, present


def episode_starts(period: np.ndarray, horizon: int) -> np.ndarray:
    """First frame of each episode: consecutive H steps within one period (the H + 1-th frame,
    the final observation, also in it); the tail of a period shorter than that is left out.
    """
    starts = []
    for p in np.unique(period):
        idx = np.flatnonzero(period == p)
        for s in range(idx[0], idx[-1] - horizon + 1, horizon):
            starts.append(s)
    return np.asarray(starts, dtype=np.int64)


def build_demonstrations(frames: TeamFrames, formation: Formation, horizon: int,
                         goal_kind: str = "formation", max_speed: float = MAX_SPEED,
                         extra: dict[str, Any] | None = None) -> Demonstrations:
    """The team's frames as Demonstrations with `formation`'s slots as goals.

    Args:
        frames: one team's frames (team_frames).
        formation: slots and a reference over the same frames.
        horizon: H steps per episode.
        goal_kind: "formation" (label-free slots: labels need a matching) or "roles" (the
            identity template: slot k is column k's, so z are goal indices).
        max_speed: tracking-jump threshold, m/s.
        extra: more metadata.

    Returns:
        Demonstrations with `present`, positions, per-step goals and the lineup roles as hidden
        labels; episodes with no observed agent-step are left out.
    """
    x = frames.x
    f, n, _ = x.shape
    if formation.reference.shape[0] != f:
        raise InputError(f"formation: fitted on {formation.reference.shape[0]} frames, the data has {f}")
    if horizon < 1 or f < horizon + 1:
        raise InputError(f"--horizon {horizon}: need 1 <= H < {f} frames")
    velocity, action, present = movement(x, frames.rate, max_speed)
    team_velocity = np.zeros((f, 2))
    team_velocity[1:] = np.diff(formation.reference, axis=0)
    obs = observe(x, np.nan_to_num(velocity), formation.reference, team_velocity, frames.mates,
                  frames.opponents, frames.ball)
    goals = formation.goals()  # [F, K, 2]
    starts = episode_starts(frames.period, horizon)
    steps = starts[:, None] + np.arange(horizon + 1)[None, :]  # [M, H+1]
    seen = present[steps[:, :horizon]]  # [M, H, N]
    keep = seen.any((1, 2))
    if not keep.any():
        raise InputError("dataset: no player of the team is seen on three consecutive frames; "
                         "nothing to learn from")
    steps, seen, starts = steps[keep], seen[keep], starts[keep]
    obs_ep = obs[steps]  # [M, H+1, N, D]
    obs_ep[:, :horizon][~seen] = 0.0
    pos = np.nan_to_num(x[steps], nan=0.0)
    pos[:, :horizon][~seen] = 0.0
    act = np.where(seen[..., None], np.nan_to_num(action[steps[:, :horizon]]), 0.0)
    labels = np.broadcast_to(np.arange(n), seen.shape).copy()
    team = frames.team
    meta = {"source": "kloppy", "labels": LABELS,
            "sports": {"team": team.name, "ground": team.ground, "columns": list(team.columns),
                       "roles": list(team.roles), "players": list(team.players),
                       "rate": frames.rate, "horizon": horizon, "goals": goal_kind,
                       "periods": sorted({int(p) for p in frames.period}), "max_speed": max_speed,
                       "episode_frames": frames.frames[starts].tolist(), "obs_layout": OBS_LAYOUT,
                       "slots": formation.slots.tolist(), **(extra or {})}}
    return Demonstrations.from_arrays(observations=obs_ep.astype(np.float32), actions=act.astype(np.float32),
                                      goals=goals[steps].astype(np.float32), assignments=labels,
                                      metadata=meta, positions=pos.astype(np.float32), present=seen)
