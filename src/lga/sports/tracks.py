"""A kloppy `TrackingDataset` as arrays: each team's outfield players as role columns on a
regular time grid, NaN wherever a player was not seen (nothing is interpolated), and per frame
the direction each team attacks, so that an importer can rotate every half to one direction.

Role columns. A team's outfield starters (kloppy's `Player.starting`; the goalkeeper left out:
by his lineup position, or where no position says so, the starter whose mean position lies
nearest his own goal) are the N columns, in lineup order. A substitute continues a column: in
the order substitutes are first seen, each takes the column whose current player was last seen
before the substitute's first detection, the one last seen latest (the player he replaced has
left the pitch); a column's player is its starter until then. Detections of a replaced player
after that (mis-identifications) are dropped and counted. The column's lineup role is its
starter's: the hidden label, for evaluation only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lga.errors import InputError

METRIC = "secondspectrum"  # kloppy's coordinate system in metres, origin at the centre spot


@dataclass(frozen=True)
class TeamTracks:
    """One team's outfield players as N role columns; F frames of the grid."""

    name: str
    ground: str  # "home" or "away"
    columns: tuple[str, ...]  # [N] the starter of each column
    roles: tuple[str, ...]  # [N] the starter's lineup role (kloppy's code, "?" if unknown)
    positions: np.ndarray  # [F, N, 2] float64 metres, NaN where the column's player was not seen
    occupant: np.ndarray  # [F, N] int: which entry of `players` holds the column
    players: tuple[str, ...]  # every outfield player who holds a column at some frame
    keeper: np.ndarray  # [F, 2] the goalkeeper, NaN where unseen
    attack: np.ndarray  # [F] +1 where the team attacks +x, -1 where it attacks -x
    dropped: int = 0  # detections of a replaced player after his substitute came on


@dataclass(frozen=True)
class MatchTracks:
    """Both teams and the ball on one time grid of `rate` steps per second."""

    rate: float
    period: np.ndarray  # [F] int period id of each frame
    time: np.ndarray  # [F] seconds since the period's start
    ball: np.ndarray  # [F, 2] metres, NaN where not tracked
    teams: dict[str, TeamTracks]  # by ground: "home", "away"
    unidentified: int = 0  # detections without a player identity, left out
    source: dict[str, Any] = field(default_factory=dict)  # provider, match, frame rate

    def team(self, which: str) -> TeamTracks:
        """The team by ground ("home", "away") or by name; an InputError names the choices."""
        for t in self.teams.values():
            if which in (t.ground, t.name):
                return t
        names = ", ".join(f"{t.ground} ({t.name})" for t in self.teams.values())
        raise InputError(f"--team {which}: no such team in this match; choose one of {names}")

    def opponent(self, team: TeamTracks) -> TeamTracks:
        """The other team."""
        return next(t for t in self.teams.values() if t.ground != team.ground)


def _direction(orientation: str, ground: str, period: int) -> int:
    """+1 if the team attacks +x in that period under kloppy's orientation, else -1."""
    first = {"home-away": "home", "away-home": "away"}.get(orientation)
    if first is not None:
        return 1 if (ground == first) == (period % 2 == 1) else -1
    static = {"fixed-home-away": "home", "fixed-away-home": "away"}[orientation]
    return 1 if ground == static else -1


def _grid(dataset: Any, rate: float) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    """(record index, grid frame) pairs on a grid of `rate` frames per second, and each grid
    frame's period id and time. A record lies on the grid when its timestamp is within half a
    source frame of a grid time; grid frames no record lies on stay empty (every position NaN).
    """
    source_rate = float(dataset.metadata.frame_rate or rate)
    if not 0 < rate <= source_rate:
        raise InputError(f"--rate {rate}: must lie in (0, {source_rate:g}], the data's frame rate")
    tol = 0.5 / source_rate * rate + 1e-9  # in grid steps
    periods = [p.id for p in dataset.metadata.periods]
    offset, starts, lengths = 0, {}, {}
    for pid in periods:  # grid frames per period: up to its last record
        times = [r.timestamp.total_seconds() for r in dataset.records if r.period.id == pid]
        if not times:
            continue
        starts[pid], lengths[pid] = offset, int(round(max(times) * rate)) + 1
        offset += lengths[pid]
    pairs, seen = [], set()
    for index, record in enumerate(dataset.records):
        pid = record.period.id
        if pid not in starts:
            continue
        step = record.timestamp.total_seconds() * rate
        j = int(round(step))
        frame = starts[pid] + j
        if abs(step - j) <= tol and frame not in seen:
            seen.add(frame)
            pairs.append((index, frame))
    period = np.concatenate([np.full(lengths[p], p) for p in starts]) if starts else np.zeros(0, int)
    time = np.concatenate([np.arange(lengths[p]) / rate for p in starts]) if starts else np.zeros(0)
    return pairs, period, time


def _keeper(players: list[Any], mean_x: dict[str, float]) -> str:
    """The goalkeeper's player_id among the starters: by lineup position, else by data."""
    for p in players:
        pos = p.starting_position
        if pos is not None and "goalkeeper" in str(pos).lower():
            return str(p.player_id)
    seen = [p for p in players if str(p.player_id) in mean_x]
    if not seen:
        raise InputError("dataset: no starter of a team was tracked; give tracking data with player "
                         "identities")
    return str(min(seen, key=lambda p: mean_x[str(p.player_id)]).player_id)


def load_tracks(dataset: Any, rate: float) -> MatchTracks:
    """The tracking dataset's two teams as role columns on a grid of `rate` frames per second.

    Args:
        dataset: a kloppy TrackingDataset of any provider, with both teams' lineups, player
            identities and a known orientation (kloppy's metadata.orientation).
        rate: grid frames per second (at most the data's frame rate).

    Returns:
        MatchTracks; positions in metres (kloppy's secondspectrum system), not rotated.

    Raises:
        InputError: no two teams, no identified players, or no orientation (one line each).
    """
    teams = list(getattr(dataset.metadata, "teams", None) or [])
    if len(teams) != 2 or not all(t.players for t in teams):
        raise InputError("dataset: it has no two teams with their players in kloppy's metadata; the "
                         "importer maps players to role columns, so it needs the lineups")
    orientation = getattr(dataset.metadata.orientation, "value", None)
    if orientation not in ("home-away", "away-home", "fixed-home-away", "fixed-away-home"):
        raise InputError(f"dataset: orientation {orientation!r}: the ends each team attacks per period "
                         "are unknown; set kloppy's orientation (e.g. dataset.transform(to_orientation="
                         "'HOME_AWAY')) before importing")
    dataset = dataset.transform(to_coordinate_system=METRIC)  # metres, whatever the provider's
    pairs, period, time = _grid(dataset, rate)
    f = len(period)
    ids = {str(p.player_id): (t, p) for t in teams for p in t.players}
    track: dict[str, np.ndarray] = {}  # player_id -> [F, 2]
    ball = np.full((f, 2), np.nan)
    unidentified = 0
    for index, frame in pairs:
        record = dataset.records[index]
        if record.ball_coordinates is not None and record.ball_coordinates.x is not None:
            ball[frame] = (record.ball_coordinates.x, record.ball_coordinates.y)
        for player, data in record.players_data.items():
            pid = str(player.player_id)
            if pid not in ids or data.coordinates is None:
                unidentified += 1
                continue
            if pid not in track:
                track[pid] = np.full((f, 2), np.nan)
            track[pid][frame] = (data.coordinates.x, data.coordinates.y)
    if not track:
        raise InputError("dataset: no detection carries a player identity; the importer needs "
                         "identified players to follow a role column")
    built = {}
    for team in teams:
        ground = str(team.ground).lower()
        attack = np.array([_direction(orientation, ground, int(p)) for p in period], dtype=np.float64)
        built[ground] = _team_tracks(team, ground, track, attack, f)
    source = {"provider": str(getattr(dataset.metadata.provider, "value", dataset.metadata.provider)),
              "game_id": str(getattr(dataset.metadata, "game_id", "") or ""),
              "frame_rate": float(dataset.metadata.frame_rate or rate), "orientation": orientation}
    return MatchTracks(rate=rate, period=period, time=time, ball=ball, teams=built,
                       unidentified=unidentified, source=source)


def _seen(xy: np.ndarray) -> np.ndarray:
    return np.flatnonzero(~np.isnan(xy[:, 0]))


def _team_tracks(team: Any, ground: str, track: dict[str, np.ndarray], attack: np.ndarray,
                 f: int) -> TeamTracks:
    """Columns, substitutes and the goalkeeper of one team (the rules of the module docstring)."""
    players = list(team.players)
    starters = [p for p in players if p.starting]
    if not starters:  # no lineup flag: those seen in the first frame any of them is seen
        first_seen = {str(p.player_id): _seen(track[str(p.player_id)])[0] for p in players
                      if str(p.player_id) in track}
        if first_seen:
            earliest = min(first_seen.values())
            starters = [p for p in players if first_seen.get(str(p.player_id)) == earliest]
    ours = {str(p.player_id) for p in players}
    mean_x = {pid: float(np.nanmean(track[pid][:, 0] * attack)) for pid in track
              if pid in ours and len(_seen(track[pid]))}
    keeper_id = _keeper(starters or players, mean_x)
    outfield = [p for p in starters if str(p.player_id) != keeper_id]
    if len(outfield) < 2:
        raise InputError(f"dataset: team {team.name} has {len(outfield)} identified outfield starters; "
                         "the importer needs each team's lineup (kloppy's Player.starting)")
    n = len(outfield)
    names = [p.full_name for p in outfield]
    roles = [("?" if p.starting_position is None or "unknown" in str(p.starting_position).lower()
              else str(getattr(p.starting_position, "code", p.starting_position))) for p in outfield]
    holders = [str(p.player_id) for p in outfield]  # the current player of each column
    starts = [0] * n
    occupant = np.full((f, n), -1, dtype=np.int64)
    roster = list(holders)
    subs = [p for p in players if not p.starting and str(p.player_id) in track
            and str(p.player_id) != keeper_id]
    subs.sort(key=lambda p: _seen(track[str(p.player_id)])[0])
    reigns = []  # (column, player index, from frame)
    for c in range(n):
        reigns.append((c, c, 0))
    for sub in subs:
        pid = str(sub.player_id)
        first = int(_seen(track[pid])[0])
        last = [int(_seen(track[h])[-1]) if h in track and len(_seen(track[h])) else -1 for h in holders]
        gone = [c for c in range(n) if last[c] < first and starts[c] <= first]
        if not gone:  # nobody has left yet: the column whose player is seen least after `first`
            after = [int((_seen(track[h]) >= first).sum()) if h in track else 0 for h in holders]
            gone = [int(np.argmin(after))]
        column = max(gone, key=lambda c: last[c])
        holders[column], starts[column] = pid, first
        roster.append(pid)
        names_index = len(roster) - 1
        reigns.append((column, names_index, first))
    positions = np.full((f, n, 2), np.nan)
    dropped = 0
    reigns.sort(key=lambda r: (r[0], r[2]))
    for column in range(n):
        mine = [r for r in reigns if r[0] == column]
        for j, (_, who, start) in enumerate(mine):
            stop = mine[j + 1][2] if j + 1 < len(mine) else f
            xy = track.get(roster[who])
            occupant[start:stop, column] = who
            if xy is not None:
                positions[start:stop, column] = xy[start:stop]
                dropped += int((~np.isnan(xy[stop:, 0])).sum()) if stop < f else 0
    everyone = {str(p.player_id): p.full_name for p in players}
    keeper = track.get(keeper_id, np.full((f, 2), np.nan))
    return TeamTracks(name=str(team.name), ground=ground, columns=tuple(names), roles=tuple(roles),
                      positions=positions, occupant=occupant,
                      players=tuple(everyone[pid] for pid in roster), keeper=keeper, attack=attack,
                      dropped=dropped)
