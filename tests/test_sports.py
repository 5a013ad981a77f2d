"""lga.sports on tiny data: kloppy's own samples (Metrica EPTS, TRACAB), a planted match built
from kloppy-like objects (substitutions, keepers, halves, missing players), and a planted
formation with known slot exchanges."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from datetime import timedelta
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lga.config import preset_config
from lga.errors import InputError
from lga.methods.base import TrainingData
from lga.sports.formation import assign_slots, fit_formation, reference_without
from lga.sports.importer import TeamFrames, build_demonstrations, movement, team_frames
from lga.sports.method import FormationLGA
from lga.sports.movement import average_displacement, ghost_rollouts, paired_ci, rollout_starts
from lga.sports.roles import role_recovery, seen_argmax
from lga.sports.tracks import load_tracks
from lga.trainer import train

kloppy = pytest.importorskip("kloppy")
FILES = Path(kloppy.__file__).parent / "tests" / "files"


# --- a planted match of kloppy-like objects --------------------------------------------------

class _Player(SimpleNamespace):
    __hash__ = object.__hash__  # kloppy keys frames' players_data by player


def _player(pid: str, starting: bool, position: str | None = None) -> _Player:
    return _Player(player_id=pid, starting=starting, full_name=f"P{pid}", starting_position=position)


def planted_match(unseen: set[tuple[int, str]] = frozenset(), anonymous: bool = False,
                  orientation: str = "home-away", h3_leaves: int | None = None):
    """Two teams of a keeper, three outfield starters and one substitute; 2 periods of 40
    frames at 10 Hz. Home's starter h2 leaves after frame 25 of period 2 and h9 takes over;
    with h3_leaves, h3 is not seen after that frame of period 2 (injured, not replaced)."""
    home = [_player("h0", True, "Goalkeeper"), _player("h1", True, "Left Back"),
            _player("h2", True, "Striker"), _player("h3", True, "Right Back"),
            _player("h9", False, "Striker")]
    away = [_player("a0", True), _player("a1", True), _player("a2", True), _player("a3", True)]
    teams = [SimpleNamespace(name="Home", ground="home", players=home),
             SimpleNamespace(name="Away", ground="away", players=away)]
    # home attacks +x in period 1 (home-away), -x in period 2; the keeper stands at its own goal
    spots = {"h0": (-45, 0), "h1": (-10, 20), "h2": (10, 0), "h3": (-10, -20), "h9": (10, 0),
             "a0": (45, 0), "a1": (10, -20), "a2": (-10, 0), "a3": (10, 20)}
    records = []
    for period in (1, 2):
        sign = 1 if period == 1 else -1
        for f in range(40):
            data = {}
            for team in (home, away):
                for p in team:
                    if p.player_id == "h9" and (period == 1 or f <= 25):
                        continue
                    if p.player_id == "h2" and period == 2 and f > 25:
                        continue
                    if p.player_id == "h3" and period == 2 and h3_leaves is not None and f > h3_leaves:
                        continue
                    if (f, p.player_id) in unseen:
                        continue
                    x, y = spots[p.player_id]
                    key = _player("anon", False) if anonymous else p
                    data[key] = SimpleNamespace(coordinates=SimpleNamespace(x=sign * (x + 0.1 * f),
                                                                            y=sign * y))
            records.append(SimpleNamespace(period=SimpleNamespace(id=period),
                                           timestamp=timedelta(seconds=f / 10), players_data=data,
                                           ball_coordinates=SimpleNamespace(x=0.0, y=0.0)))
    metadata = SimpleNamespace(teams=teams, orientation=SimpleNamespace(value=orientation),
                               periods=[SimpleNamespace(id=1), SimpleNamespace(id=2)], frame_rate=10,
                               provider=SimpleNamespace(value="planted"), game_id="0",
                               coordinate_system=None)
    return SimpleNamespace(metadata=metadata, records=records, transform=lambda **_: dataset_ref[0])


dataset_ref: list = []


def _load(rate: float = 10.0, **kw):
    ds = planted_match(**kw)
    dataset_ref[:] = [ds]
    return load_tracks(ds, rate)


@pytest.mark.parametrize("h3_leaves", [None, 10])
def test_columns_follow_substitutes_and_the_keeper_is_left_out(h3_leaves):
    # with h3 gone before the substitute comes on, the substitute still takes h2's column: the
    # player last seen latest before him
    match = _load(h3_leaves=h3_leaves)
    home = match.team("home")
    assert home.columns == ("Ph1", "Ph2", "Ph3") and home.roles == ("Left Back", "Striker", "Right Back")
    change = np.flatnonzero(np.diff(home.occupant[:, 1]))
    assert len(change) == 1 and match.period[change[0] + 1] == 2 and match.time[change[0] + 1] == 2.6
    assert home.players[home.occupant[-1, 1]] == "Ph9"
    assert (home.occupant[:, [0, 2]] == [[0, 2]]).all()
    # no positional label on the away side: the keeper is the starter nearest his own goal
    assert match.team("away").columns == ("Pa1", "Pa2", "Pa3")


def test_each_half_is_rotated_not_mirrored():
    match = _load()
    frames = team_frames(match, "home")
    for period in (1, 2):
        x = frames.x[frames.period == period]
        # attacking +x in both halves, the left back on the left (+y) in both
        assert np.nanmean(x[:, 1, 0]) > 0 > np.nanmean(x[:, 0, 0])
        assert np.nanmean(x[:, 0, 1]) == pytest.approx(20) and np.nanmean(x[:, 2, 1]) == pytest.approx(-20)
    away = team_frames(match, "away")
    assert np.nanmean(away.opponents[:, 0, 0]) > 0  # home's left back, in away's frame
    assert np.nanmean(away.x[:, 1, 0]) > 0  # away's a2 attacks +x in away's own frame


def test_an_unseen_player_is_masked_never_filled_in():
    unseen = {(f, "h1") for f in range(10, 14)}
    match = _load(unseen=unseen)
    frames = team_frames(match, "home", (1,))
    assert np.isnan(frames.x[10:14, 0]).all()
    _, _, present = movement(frames.x, match.rate)
    assert not present[9:15, 0].any() and present[2:9, 0].all() and present[15:38, 0].all()
    demos = build_demonstrations(frames, fit_formation(frames.x, match.rate, seed=0), horizon=8)
    assert demos.present is not None and demos.positions is not None
    hidden = ~demos.present
    assert hidden.any() and not demos.actions[hidden].any() and not demos.positions[:, :-1][hidden].any()
    assert not demos.observations[:, :-1][hidden].any()
    assert np.array_equal(demos.hidden_assignments[0, 0], [0, 1, 2])
    assert demos.unlabeled().hidden_assignments is None


def test_a_tracking_jump_is_masked():
    x = np.zeros((6, 1, 2))
    x[:, 0, 0] = [0, 0.5, 1.0, 9.0, 9.5, 10.0]  # 8 m in a tenth of a second
    _, action, present = movement(x, 10.0)
    assert present.tolist() == [[False], [True], [False], [False], [True], [False]]
    assert action[1, 0, 0] == pytest.approx(0.5)


@pytest.mark.parametrize("case, message", [
    ({"anonymous": True}, "no detection carries a player identity"),
    ({"orientation": "ball-owning-team"}, "orientation"),
])
def test_a_dataset_that_cannot_be_mapped_is_refused_in_one_line(case, message):
    with pytest.raises(InputError, match=message) as e:
        _load(**case)
    assert "\n" not in str(e.value)


def test_a_dataset_without_teams_is_refused():
    ds = planted_match()
    ds.metadata.teams = []
    with pytest.raises(InputError, match="no two teams"):
        load_tracks(ds, 10.0)


# --- kloppy's own samples ---------------------------------------------------------------------

@pytest.mark.parametrize("provider, meta, raw, rate", [
    ("metrica", "epts_metrica_metadata.xml", "epts_metrica_tracking.txt", 5.0),
    ("tracab", "tracab_meta.xml", "tracab_raw.dat", 25.0),
])
def test_the_importer_reads_two_kloppy_providers(provider, meta, raw, rate):
    from lga.sports.importer_cli import import_team, load_kloppy

    ds = load_kloppy(provider, FILES / meta, FILES / raw)
    demos = import_team(ds, "home", None, rate, 2, "formation", 2, 0)
    assert demos.n_agents == 10 and demos.n_goals == 10 and demos.present is not None
    assert demos.present.any()
    # a present agent-step's position is the player's tracked position in metres (kloppy's
    # metric system), rotated where home attacks -x
    metric = ds.transform(to_coordinate_system="secondspectrum")
    tracks = load_tracks(ds, rate)
    home = tracks.team("home")
    m, t, i = (int(v[0]) for v in np.nonzero(demos.present))
    frame = demos.metadata["sports"]["episode_frames"][m] + t
    player = next(p for p in metric.metadata.teams[0].players if p.full_name == home.columns[i])
    record = next(r for r in metric.records if player in r.players_data
                  and abs(r.timestamp.total_seconds() * rate - (frame - np.flatnonzero(
                      tracks.period == r.period.id)[0])) < 1e-6)
    xy = record.players_data[player].coordinates
    sign = home.attack[frame]
    assert demos.positions[m, t, i] == pytest.approx(np.float32([sign * xy.x, sign * xy.y]), abs=1e-4)


def test_lga_import_from_kloppy_writes_a_dataset_and_evaluate_refuses_it(tmp_path):
    lga = [sys.executable, "-m", "lga.cli"]
    out = tmp_path / "tracab.npz"
    done = subprocess.run(lga + ["import", str(FILES / "tracab_raw.dat"), "--from", "kloppy", "--provider",
                                 "tracab", "--meta-data", str(FILES / "tracab_meta.xml"), "--rate", "25",
                                 "--horizon", "2", "--starts", "1", "--out", str(out)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "agents observed" in done.stdout
    run = tmp_path / "run"
    done = subprocess.run(lga + ["train", "--method", "bc", "--data", str(out), "--iterations", "1",
                                 "--steps-per-iteration", "2", "--out", str(run)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    done = subprocess.run(lga + ["evaluate", str(run)], capture_output=True, text=True)
    assert done.returncode == 2 and "tracking data (kloppy)" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    done = subprocess.run(lga + ["infer", str(run), "--data", str(out), "--out", str(tmp_path / "l.npz")],
                          capture_output=True, text=True)
    assert done.returncode == 0 and "lineup roles recovered" in done.stdout, done.stderr


# --- role recovery, planted formation, movement ----------------------------------------------

def test_role_recovery_matches_slots_to_roles_once():
    slots = np.array([[2, 0, 1]] * 5 + [[2, 1, 0]] * 2)  # [steps, columns]
    out = role_recovery(slots, 3)
    assert out["recovered"] == 3 and out["matched"] == [2, 0, 1]
    both = np.array([[0, 0, 2]] * 4 + [[1, 0, 2]] * 3)  # columns 0 and 1 both mostly in slot 0
    assert role_recovery(np.where(both >= 0, both, -1), 3)["recovered"] == 2


def planted_formation(seed: int = 0, frames_: int = 160, hide: float = 0.35):
    """N = K = 4 players mean-reverting to slots that move with a drifting team; players 0 and 1
    exchange slots at frame 80; each agent-frame is unseen with probability `hide`."""
    rng = np.random.default_rng(seed)
    slots = np.array([[-15.0, 10.0], [-15.0, -10.0], [10.0, 10.0], [10.0, -10.0]])
    team = np.cumsum(rng.normal(0, 0.3, size=(frames_, 2)), 0)
    truth = np.tile(np.arange(4), (frames_, 1))
    truth[80:, [0, 1]] = [1, 0]
    x = np.empty((frames_, 4, 2))
    x[0] = team[0] + slots[truth[0]]
    for t in range(1, frames_):
        target = team[t] + slots[truth[t]]
        x[t] = x[t - 1] + 0.3 * (target - x[t - 1]) + rng.normal(0, 0.4, size=(4, 2))
    seen = rng.random((frames_, 4)) > hide
    x[~seen] = np.nan
    team_tracks = SimpleNamespace(name="T", ground="home", columns=("a", "b", "c", "d"),
                                  roles=("LB", "RB", "LW", "RW"), players=("a", "b", "c", "d"))
    frames = TeamFrames(x=x, mates=x, opponents=np.full((frames_, 4, 2), np.nan),
                        ball=np.full((frames_, 2), np.nan), period=np.ones(frames_, dtype=int),
                        frames=np.arange(frames_), rate=2.0, team=team_tracks)  # type: ignore[arg-type]
    return frames, truth, slots


def _slot_map(found: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """The planted slot each found slot is nearest to (the formation is found up to order)."""
    d = ((found[:, None] - (slots - slots.mean(0))[None]) ** 2).sum(-1)
    return d.argmin(1)


def test_the_proposer_and_lga_recover_a_planted_exchange_through_missing_players():
    frames, truth, slots = planted_formation()
    proposer = fit_formation(frames.x, frames.rate, seed=0, starts=3)
    to_planted = _slot_map(proposer.slots, slots)
    assert sorted(to_planted) == [0, 1, 2, 3]
    assert np.abs(proposer.slots - (slots - slots.mean(0))[to_planted]).max() < 1.0
    demos = build_demonstrations(frames, proposer, horizon=20)
    cfg = replace(preset_config("lga"), seed=0, iterations=3, max_iterations=3, candidates=None,
                  steps_per_iteration=30, final_fit=False,
                  model=replace(preset_config("lga").model, hidden=16))
    method = FormationLGA(cfg, torch.full((4, 2), 4.0))
    model = train(demos.unlabeled(), cfg, method=method).model
    data = TrainingData.from_demonstrations(demos.unlabeled())
    lam = method.posterior(model, data)[0].view(demos.n_episodes, 20, 4, 4).numpy()
    inferred = to_planted[lam.argmax(-1)]  # [M, H, N] in planted slots
    starts = np.asarray(demos.metadata["sports"]["episode_frames"])
    want = truth[starts[:, None] + np.arange(20)[None]]
    assert demos.present is not None
    assert (inferred == want)[demos.present].mean() > 0.97
    # masked agent-steps carry no evidence: the chain carries the slot through them, where a
    # per-frame step has nothing to assign
    assert (inferred == want)[~demos.present].mean() > 0.9
    assert role_recovery(seen_argmax(lam, demos.present), 4)["recovered"] == 4
    hung = assign_slots(frames.x, proposer.reference, proposer.slots)
    assert (hung == -1).sum() == np.isnan(frames.x[..., 0]).sum()


def test_constant_velocity_ghosts_follow_a_straight_line_exactly():
    frames, _, _ = planted_formation(hide=0.0)
    x = np.cumsum(np.ones((frames.x.shape[0], 4, 2)) * [0.5, -0.25], 0)
    frames = replace(frames, x=x, mates=x)
    formation = fit_formation(x, frames.rate, seed=0)
    demos = build_demonstrations(frames, formation, horizon=20)
    starts = rollout_starts(demos, frames, 5)
    reference = np.broadcast_to(formation.reference, (4, *formation.reference.shape))  # [N, F, 2]
    paths, real = ghost_rollouts(frames, reference, formation.slots, starts, None, None, 8)
    err = average_displacement(paths, real, 8)
    assert np.isnan(err[0]).all()  # the first frame has no velocity to roll out from
    assert np.isfinite(err[1:]).all() and np.abs(err[1:]).max() < 1e-9


def test_a_ghost_reads_a_team_reference_its_own_real_path_never_enters():
    frames, _, _ = planted_formation(hide=0.2)
    formation = fit_formation(frames.x, frames.rate, seed=0)
    base = reference_without(formation, frames.x, frames.rate)  # [N, F, 2]
    moved = frames.x.copy()
    moved[:, 2] += [30.0, -20.0]  # player 2 somewhere else entirely
    other = reference_without(formation, moved, frames.rate)
    assert np.array_equal(base[2], other[2])
    assert np.abs(base[[0, 1, 3]] - other[[0, 1, 3]]).max() > 1.0


class HeadForTheGoal:
    """A planted decoder: each step covers a tenth of the way to the goal it is given."""

    def mean_action(self, x):
        return 0.1 * x.goal


@pytest.mark.parametrize("switch_rate", [0.0, 0.2, 1.0])
def test_ghosts_head_for_the_slots_the_chain_expects_after_j_steps(switch_rate):
    frames, _, _ = planted_formation(hide=0.0)
    f = frames.x.shape[0]
    slots = np.array([[-15.0, 10.0], [-15.0, -10.0], [10.0, 10.0], [10.0, -10.0]])
    reference = np.zeros((4, f, 2))  # [N, F, 2]: the slots are the goals
    demos = build_demonstrations(frames, fit_formation(frames.x, frames.rate, seed=0), horizon=20)
    starts = rollout_starts(demos, frames, 5)
    start_slot = np.tile([2, 3, 0, 1], (len(starts.frame), 1))  # [S, N]
    paths, _ = ghost_rollouts(frames, reference, slots, starts, np.eye(4)[start_slot],
                              HeadForTheGoal(), 8, switch_rate)  # type: ignore[arg-type]
    pos = frames.x[starts.frame]  # [S, N, 2]
    for j in range(8):  # after j steps: in the start slot w.p. (1 - eps)^j, else one of the K at random
        stay = (1 - switch_rate) ** j
        target = stay * slots[start_slot] + (1 - stay) * slots.mean(0)
        pos = pos + 0.1 * (target - pos)
        assert np.abs(paths[:, :, j] - pos).max() < 1e-5  # float32 inputs


def test_the_paired_interval_is_the_constant_difference_when_it_does_not_vary():
    a = np.arange(20, dtype=float)
    mean, low, high = paired_ci(a + 0.5, a, np.repeat(np.arange(5), 4))
    assert mean == low == high == pytest.approx(0.5)
    mean, low, high = paired_ci(np.r_[a, np.nan], np.r_[a, 1.0] - 1.0, np.arange(21))
    assert mean == pytest.approx(1.0)


def test_the_filtered_prediction_never_reads_the_action_it_predicts():
    from lga.models import DecoderSpec, GaussianPolicy

    frames, _, _ = planted_formation(frames_=60)
    demos = build_demonstrations(frames, fit_formation(frames.x, frames.rate, seed=0), horizon=20)
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(demos), preset_config("lga").model)
    method = FormationLGA(replace(preset_config("lga"), candidates=None), torch.full((4, 2), 4.0))
    base = method.filtered(model, TrainingData.from_demonstrations(demos.unlabeled())).view(-1, 20, 4, 4)
    assert demos.present is not None
    m, t, i = (int(v[0]) for v in np.nonzero(demos.present[:, 5:15]))
    t += 5
    actions = demos.actions.copy()
    actions[m, t, i] += 3.0
    changed = replace(demos, actions=actions)
    other = method.filtered(model, TrainingData.from_demonstrations(changed.unlabeled())).view(-1, 20, 4, 4)
    assert torch.equal(base[:, : t + 1], other[:, : t + 1])
    assert not torch.equal(base[m, t + 1:], other[m, t + 1:])
