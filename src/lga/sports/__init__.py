"""Team sports tracking data for lga (the optional extra `lga[sports]`).

- `tracks`: a kloppy TrackingDataset as per-team position arrays on a regular time grid, each
  team's outfield players as role columns, ends normalised per half by rotation.
- `formation`: the goal proposer, formation slots that move with the team, from positions alone.
- `importer`: one team of a match as `Demonstrations` (observations, displacements, masks).
- `roles`: role recovery against the lineup roles (evaluation only).
- `movement`: held-out next-step and open-loop (ghost) movement prediction.
- `match`: the whole measurement of docs/real-match.md (`python -m lga.sports.match`).
- `figures`: the slots on a pitch, each player's slot over time, ghost rollouts.
"""
