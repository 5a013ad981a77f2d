"""The measurement of docs/real-match.md on one match of kloppy tracking data.

    python -m lga.sports.match --out runs/match            # SkillCorner's Bayern - Dortmund
    python -m lga.sports.match --out runs/match --seeds 1   # a few minutes

For each team and half (the player-halves of the table): the identity template, the label-free
formation EM of each seed (one k-means start: the baseline), the proposer (the best of
`starts` k-means starts by its objective) and lga on the proposer's slots (FormationLGA;
`--actions-only` adds the paper's emission alone, seed 0), each read as every column's most
frequent slot (lga.sports.roles). Then every team-half's models predict the other half's
movement (train on one half, test on the other): next-step error and NLL and ghost rollouts of
2, 4 and 8 s, for lga, bc (a random slot map, as trained; and averaged over the slots), the
oracle on the lineup roles and constant velocity. Writes records.json and table.md to --out and
prints the table; `--figures` draws docs/real-match's figures from the same run.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga.config import TrainConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.io import atomic_write
from lga.methods.base import TrainingData
from lga.sports.formation import Formation, fit_formation, fit_template, reference_without
from lga.sports.importer import TeamFrames, build_demonstrations, team_frames
from lga.sports.method import FormationLGA
from lga.sports.movement import (
    HORIZONS,
    average_displacement,
    constant_velocity,
    episodes_of_rows,
    ghost_rollouts,
    model_step_predictions,
    paired_ci,
    residual_variance,
    rollout_starts,
    step_scores,
)
from lga.sports.roles import role_recovery, seen_argmax
from lga.sports.tracks import MatchTracks, load_tracks
from lga.trainer import train

ROLLOUT_EVERY = 4  # rollout starts every this many steps of a test episode
BC_AVERAGED = "bc, averaged over slots"


def skillcorner_match(rate: float) -> MatchTracks:
    """The SkillCorner open data match kloppy ships in its wheel (Bayern - Dortmund, 9 Nov 2019)."""
    import importlib.util

    from lga.sports.importer_cli import load_kloppy

    spec = importlib.util.find_spec("kloppy")
    if spec is None or spec.origin is None:
        raise InputError("kloppy: not installed; pip install 'lga[sports]'")
    files = Path(spec.origin).parent / "tests" / "files"
    dataset = load_kloppy("skillcorner", files / "skillcorner_match_data.json",
                          files / "skillcorner_structured_data.json")
    return load_tracks(dataset, rate)


def lga_config(seed: int, iterations: int, hidden: int, threads: int) -> TrainConfig:
    """lga's default preset for this data: every slot scored (K = 10), a smaller decoder."""
    base = preset_config("lga")
    return replace(base, seed=seed, candidates=None, iterations=min(base.iterations, iterations),
                   max_iterations=iterations, threads=threads,
                   model=replace(base.model, hidden=hidden))


def baseline_config(method: str, seed: int, hidden: int, threads: int) -> TrainConfig:
    """bc's or the oracle's preset with lga's decoder size."""
    base = preset_config(method)  # type: ignore[arg-type]
    return replace(base, seed=seed, threads=threads, model=replace(base.model, hidden=hidden))


def _episode_slots(demos: Demonstrations, frames: TeamFrames, assignment: np.ndarray) -> np.ndarray:
    """A per-frame assignment [F, N] at the dataset's agent-steps [M, H, N], -1 where masked."""
    first = np.asarray(demos.metadata["sports"]["episode_frames"]) - frames.frames[0]
    steps = first[:, None] + np.arange(demos.horizon)[None, :]
    assert demos.present is not None
    return np.where(demos.present, assignment[steps], -1)


def _recovered(slots: np.ndarray, k: int) -> int:
    return int(role_recovery(slots, k)["recovered"])


def fit_lga(demos: Demonstrations, formation: Formation, cfg: TrainConfig,
            positions_weight: float = 1.0) -> tuple[Any, FormationLGA, np.ndarray]:
    """lga on the imported team: (model, the method with its learned eps and spread, lambda)."""
    method = FormationLGA(cfg, torch.full((len(formation.slots), 2), max(formation.objective / 2, 1.0)),
                          positions_weight)
    result = train(demos.unlabeled(), cfg, method=method)
    data = TrainingData.from_demonstrations(demos.unlabeled())
    lam, _ = method.posterior(result.scorer, data)
    return result.model, method, lam.view(demos.n_episodes, demos.horizon, demos.n_agents, -1).numpy()


def random_maps(m: int, n: int, k: int, seed: int) -> np.ndarray:
    """bc's goals at test time, as the paper gives them: a random injective map per episode  [M, N]."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.permutation(k)[:n] for _ in range(m)])


def bc_weights(demos: Demonstrations, seed: int) -> np.ndarray:
    """The goal weights bc trained on  [M, H, N, K] (its own random map per episode)."""
    from lga.methods.bc import BehaviourCloning

    data = TrainingData.from_demonstrations(demos.unlabeled())
    weights = BehaviourCloning(seed).assign(None, data, 0).weights  # type: ignore[arg-type]
    return weights.view(demos.n_episodes, demos.horizon, demos.n_agents, -1).numpy().astype(np.float64)


def uniform_weights(demos: Demonstrations) -> np.ndarray:
    """Uniform goal weights  [M, H, N, K]: bc's prediction averaged over the slots. bc trained on
    a random map per episode, so its goal input carries no information and the average over
    that map's distribution is its best guess: a stronger, role-free baseline than one random
    map, which adds the spread of a goal it cannot read.
    """
    return np.full((demos.n_episodes, demos.horizon, demos.n_agents, demos.n_goals), 1.0 / demos.n_goals)


def _one_hot(z: np.ndarray, h: int, k: int) -> np.ndarray:
    return np.repeat(np.eye(k)[z][:, None], h, axis=1)  # [M, H, N, K]


def team_half(match: MatchTracks, team: str, period: int, args: argparse.Namespace,
              log: list[str]) -> dict[str, Any]:
    """Role recovery on one team-half, and the models its movement tests need."""
    frames = team_frames(match, team, (period,))
    rate, k = match.rate, frames.x.shape[1]
    template = fit_template(frames.x, rate)
    roles_demos = build_demonstrations(frames, template, args.horizon, goal_kind="roles")
    from lga.sports.formation import assign_slots

    out: dict[str, Any] = {"team": frames.team.name, "period": period, "roles": list(frames.team.roles),
                           "columns": list(frames.team.columns), "frames": frames, "template": template,
                           "roles_demos": roles_demos, "seeds": []}
    template_slots = assign_slots(frames.x, template.reference, template.slots)
    out["template_recovered"] = _recovered(_episode_slots(roles_demos, frames, template_slots), k)
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        single = fit_formation(frames.x, rate, seed=seed, starts=1)
        proposer = fit_formation(frames.x, rate, seed=seed * args.starts, starts=args.starts)
        demos = build_demonstrations(frames, proposer, args.horizon)
        row: dict[str, Any] = {
            "seed": seed, "formation_em": _recovered(_episode_slots(demos, frames, single.assignment), k),
            "proposer": _recovered(_episode_slots(demos, frames, proposer.assignment), k),
            "proposer_starts": list(proposer.starts)}
        cfg = lga_config(seed, args.iterations, args.hidden, args.threads)
        model, method, lam = fit_lga(demos, proposer, cfg)
        assert demos.present is not None
        inferred = seen_argmax(lam, demos.present)
        row["lga"] = _recovered(inferred, k)
        row["lga_eps"] = method.eps
        if args.actions_only and seed == 0:
            _, _, lam_a = fit_lga(demos, proposer, cfg, positions_weight=0.0)
            row["lga_actions_only"] = _recovered(seen_argmax(lam_a, demos.present), k)
        row["seconds"] = round(time.perf_counter() - t0, 1)
        row.update({"model": model, "method": method, "proposer_fit": proposer, "demos": demos,
                    "inferred": inferred})
        out["seeds"].append(row)
        log.append(f"{frames.team.name} half {period} seed {seed}: formation EM {row['formation_em']}, "
                   f"proposer {row['proposer']}, lga {row['lga']} of {k} ({row['seconds']} s)")
        print(log[-1], flush=True)
    return out


def movement_scores(train_half: dict[str, Any], test_half: dict[str, Any], args: argparse.Namespace
                    ) -> list[dict[str, Any]]:
    """Every seed's lga, bc, oracle and constant velocity trained on one half, scored on the other."""
    rate = test_half["frames"].rate
    frames: TeamFrames = test_half["frames"]
    steps = int(round(max(HORIZONS) * rate))
    template = fit_template(frames.x, rate, slots=train_half["template"].slots)  # the roles on this half
    oracle_test = build_demonstrations(frames, template, args.horizon, goal_kind="roles")
    roles_ref = reference_without(template, frames.x, rate)  # [N, F, 2]
    results = []
    for row in train_half["seeds"]:
        seed = row["seed"]
        proposer: Formation = row["proposer_fit"]
        test_formation = fit_formation(frames.x, rate, slots=proposer.slots)
        test = build_demonstrations(frames, test_formation, args.horizon)
        m, h, n, k = test.n_episodes, test.horizon, test.n_agents, test.n_goals
        episode = episodes_of_rows(test)
        cluster = episode + 100_000 * (seed + 1) + 10_000 * test_half["period"] + \
            (1_000_000 if train_half["team"] != "home" else 0)
        scores: dict[str, Any] = {}
        # lga: the chain's filtered prediction of the slots
        method: FormationLGA = row["method"]
        weights = method.filtered(row["model"], TrainingData.from_demonstrations(test.unlabeled()))
        weights_np = weights.view(m, h, n, k).numpy()
        mean, log_mix, act = model_step_predictions(row["model"], test, weights_np)
        scores["lga"] = step_scores(mean, act, cluster, log_lik=log_mix)
        # bc and the oracle, trained by squared error: their NLL uses the training residuals
        bc = train(row["demos"].unlabeled(), baseline_config("bc", seed, args.hidden, args.threads)).model
        bc_fit, _, train_act = model_step_predictions(bc, row["demos"], bc_weights(row["demos"], seed))
        averaged_fit = model_step_predictions(bc, row["demos"], uniform_weights(row["demos"]))[0]
        # each method's goal weights on the test half [M, H, N, K]: its next steps and its ghosts'
        # starts read the same ones
        test_weights = {"lga": weights_np, "bc": _one_hot(random_maps(m, n, k, 10_000 + seed), h, k),
                        BC_AVERAGED: uniform_weights(test),
                        "oracle": _one_hot(np.tile(np.arange(n), (m, 1)), h, k)}
        for name, fit in (("bc", bc_fit), (BC_AVERAGED, averaged_fit)):
            mean, _, _ = model_step_predictions(bc, test, test_weights[name])
            scores[name] = step_scores(mean, act, cluster, variance=residual_variance(fit, train_act))
        oracle_cfg = baseline_config("oracle", seed, args.hidden, args.threads)
        oracle = train(train_half["roles_demos"], oracle_cfg).model
        ident = _one_hot(np.tile(np.arange(n), (train_half["roles_demos"].n_episodes, 1)),
                         train_half["roles_demos"].horizon, k)
        oracle_var = residual_variance(*model_step_predictions(oracle, train_half["roles_demos"], ident)[::2])
        mean_o, _, act_o = model_step_predictions(oracle, oracle_test, test_weights["oracle"])
        assert np.array_equal(act_o, act), "the oracle's test rows must be lga's"
        scores["oracle"] = step_scores(mean_o, act, cluster, variance=oracle_var)
        cv_train = constant_velocity(row["demos"])
        scores["constant velocity"] = step_scores(constant_velocity(test), act, cluster,
                                                  variance=residual_variance(cv_train, train_act))
        # ghost rollouts
        starts = rollout_starts(test, frames, ROLLOUT_EVERY)
        ade: dict[str, dict[float, np.ndarray]] = {}
        paths_by: dict[str, np.ndarray] = {}
        # each ghost reads a reference refitted without him: the slots' (and the oracle's roles')
        slots_ref = reference_without(test_formation, frames.x, rate)  # [N, F, 2]
        on_slots, on_roles = (slots_ref, test_formation.slots), (roles_ref, template.slots)
        for name, model, switch_rate, (ref, slots) in (
                ("lga", row["model"], method.eps, on_slots), ("bc", bc, 0.0, on_slots),
                (BC_AVERAGED, bc, 0.0, on_slots), ("oracle", oracle, 0.0, on_roles),
                ("constant velocity", None, 0.0, on_slots)):
            start_weights = test_weights[name][starts.episode, starts.step] if model is not None else None
            paths, real = ghost_rollouts(frames, ref, slots, starts, start_weights, model, steps,
                                         switch_rate)
            ade[name] = {s: average_displacement(paths, real, int(round(s * rate))).reshape(-1)
                         for s in HORIZONS}
            paths_by[name] = paths
        rollout_cluster = np.repeat(starts.episode, n) + 100_000 * (seed + 1) + \
            10_000 * test_half["period"] + (1_000_000 if train_half["team"] != "home" else 0)
        results.append({"seed": seed, "team": train_half["team"], "train": train_half["period"],
                        "test": test_half["period"], "steps": scores, "ade": ade,
                        "rollout_cluster": rollout_cluster, "paths": paths_by, "real": real,
                        "starts": starts, "test_demos": test})
    return results


METHODS = ("lga", "bc", BC_AVERAGED, "oracle", "constant velocity")


def movement_table(results: list[dict[str, Any]]) -> tuple[list[str], dict[str, Any]]:
    """Pooled means and paired 95 % CIs (lga minus each other method), clustered by episode."""
    pooled: dict[str, Any] = {}
    lines = ["| method | next-step error (cm) | next-step NLL (nats) | " +
             " | ".join(f"ADE {s:g} s (m)" for s in HORIZONS) + " |",
             "|---|---|---|" + "---|" * len(HORIZONS)]
    cat = {name: {"error": np.concatenate([r["steps"][name].error for r in results]),
                  "nll": np.concatenate([r["steps"][name].nll for r in results]),
                  **{s: np.concatenate([r["ade"][name][s] for r in results]) for s in HORIZONS}}
           for name in METHODS}
    step_cluster = np.concatenate([r["steps"]["lga"].episode for r in results])
    roll_cluster = np.concatenate([r["rollout_cluster"] for r in results])
    for name in METHODS:
        c = cat[name]
        pooled[name] = {"error_cm": float(c["error"].mean() * 100), "nll": float(c["nll"].mean()),
                        **{f"ade_{s:g}s": float(np.nanmean(c[s])) for s in HORIZONS}}
        lines.append(f"| {name} | {pooled[name]['error_cm']:.1f} | {pooled[name]['nll']:.3f} | " +
                     " | ".join(f"{pooled[name][f'ade_{s:g}s']:.2f}" for s in HORIZONS) + " |")
    lines += ["", "| lga minus | next-step error (cm) [95 % CI] | next-step NLL [95 % CI] | " +
              " | ".join(f"ADE {s:g} s (m) [95 % CI]" for s in HORIZONS) + " |",
              "|---|---|---|" + "---|" * len(HORIZONS)]
    for other in METHODS[1:]:
        error = paired_ci(cat["lga"]["error"], cat[other]["error"], step_cluster)
        diffs = {"error_cm": [v * 100 for v in error],
                 "nll": list(paired_ci(cat["lga"]["nll"], cat[other]["nll"], step_cluster))}
        for s in HORIZONS:
            diffs[f"ade_{s:g}s"] = list(paired_ci(cat["lga"][s], cat[other][s], roll_cluster))
        pooled[f"lga_minus_{other}"] = diffs
        cells = [f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]" for d in diffs.values()]
        lines.append(f"| {other} | " + " | ".join(cells) + " |")
    pooled["rows"] = {"steps": int(len(step_cluster)),
                      "rollouts": int(np.isfinite(cat["lga"][HORIZONS[0]]).sum())}
    return lines, pooled


def roles_table(halves: list[dict[str, Any]], seeds: int) -> tuple[list[str], dict[str, Any]]:
    """Role recovery pooled over the player-halves, per seed, with mean and range."""
    per_seed = {name: [sum(h["seeds"][s][name] for h in halves) for s in range(seeds)]
                for name in ("formation_em", "proposer", "lga")}
    total = sum(len(h["roles"]) for h in halves)
    template = sum(h["template_recovered"] for h in halves)
    lines = [f"| reading (of {total} player-halves) | " + " | ".join(f"seed {s}" for s in range(seeds))
             + " | mean | range |", "|---|" + "---|" * (seeds + 2)]
    names = {"formation_em": "formation EM, one k-means start (label-free baseline)",
             "proposer": "proposer: best of the starts by objective, per-frame Hungarian",
             "lga": "lga on the proposer's slots (FormationLGA)"}
    for key, label in names.items():
        v = per_seed[key]
        lines.append(f"| {label} | " + " | ".join(str(x) for x in v) +
                     f" | {np.mean(v):.1f} | {min(v)}-{max(v)} |")
    lines.append("| identity template (reads identities) | "
                 + " | ".join(str(template) for _ in range(seeds)) + f" | {template} | - |")
    if "lga_actions_only" in halves[0]["seeds"][0]:
        lines.append("| lga, the paper's emission alone (seed 0) | "
                     f"{sum(h['seeds'][0]['lga_actions_only'] for h in halves)} | " + " | ".join(
                         "" for _ in range(seeds - 1)) + (" | " if seeds > 1 else "") + " | |")
    per_half = [{"team": h["team"], "period": h["period"], "template": h["template_recovered"],
                 **{key: [r[key] for r in h["seeds"]] for key in ("formation_em", "proposer", "lga")}}
                for h in halves]
    return lines, {"per_seed": per_seed, "template": template, "player_halves": total, "per_half": per_half}


def main(argv: list[str] | None = None) -> None:
    """The command line: see the module docstring."""
    p = argparse.ArgumentParser(prog="python -m lga.sports.match", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="folder for records.json, table.md (and figures)")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..S-1 (formation starts and lga)")
    p.add_argument("--starts", type=int, default=5, help="the proposer's k-means starts per seed")
    p.add_argument("--rate", type=float, default=2.0, help="steps per second")
    p.add_argument("--horizon", type=int, default=20, help="steps per episode")
    p.add_argument("--iterations", type=int, default=15, help="lga's most EM steps")
    p.add_argument("--hidden", type=int, default=128, help="decoder units per layer (every method)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--actions-only", action="store_true", help="also lga with the paper's emission alone")
    p.add_argument("--figures", action="store_true", help="draw the figures into --out")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    match = skillcorner_match(args.rate)
    log: list[str] = []
    halves = [team_half(match, team, period, args, log) for team in ("home", "away") for period in (1, 2)]
    role_lines, roles = roles_table(halves, args.seeds)
    results = []
    for i, half in enumerate(halves):
        other = halves[i + 1 if i % 2 == 0 else i - 1]
        results += movement_scores(half, other, args)
        print(f"movement: {half['team']} trained on half {half['period']} done", flush=True)
    move_lines, move = movement_table(results)
    seconds = round(time.perf_counter() - t0, 1)
    table = "\n".join(["## Role recovery", "", *role_lines, "", "## Held-out movement", "",
                       *move_lines, "", f"({seconds} s, {args.threads} torch thread(s))"])
    print(table)
    record = {"args": vars(args), "seconds": seconds, "roles": roles, "movement": move, "log": log,
              "eps": [[r["lga_eps"] for r in h["seeds"]] for h in halves],
              "source": match.source, "unidentified": match.unidentified}
    with atomic_write(out / "records.json") as f:
        f.write(json.dumps(record, indent=2, default=lambda o: asdict(o) if hasattr(o, "__dataclass_fields__")
                           else str(o)).encode())
    with atomic_write(out / "table.md") as f:
        f.write((table + "\n").encode())
    if args.figures:
        from lga.sports.figures import draw_all

        for path in draw_all(halves, results, out):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
