"""The run verbs: `lga train`, `evaluate`, `infer` and `render`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from lga.cli.common import _threads, check_dataset_size, check_new_file, json_safe, parse_retasking
from lga.config import (
    TrainConfig,
    preset_config,
)
from lga.errors import InputError
from lga.options import apply, given


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The preset's configuration with every option the user gave applied on top.

    Args:
        args: the parsed options of `lga train`; sets torch's threads as a side effect.

    Returns:
        The TrainConfig, with the thread count resolved (--threads, else default_threads()).

    Raises:
        InputError: a value the config refuses.
    """
    base = preset_config(args.method, args.preset)
    changes = given(args, TrainConfig, skip=("method", "preset"))
    changes["threads"] = _threads(args)
    return apply(base, changes)


def cmd_train(args: argparse.Namespace) -> None:
    """`lga train`: train a method on --data into the run folder --out (resuming or replacing it
    as --resume / --force say), holding the folder's lock, and print the last metrics row.

    Args:
        args: the parsed options of `lga train`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.data.dataset import Demonstrations
    from lga.evaluation import label_monitor
    from lga.io import check_target
    from lga.lock import hold
    from lga.runs import check_data_fits, plan_run, read_run_info
    from lga.trainer import check_trainable, resolve_device, train

    cfg = train_config(args)
    resolve_device(cfg.device)
    out = Path(args.out)
    check_target(out, "--out")
    demos = Demonstrations.load(args.data)
    check_trainable(demos)
    if demos.note():
        print(demos.note(), file=sys.stderr)
    # Decide before taking the lock, so a refusal leaves the folder as it was; decide again
    # holding it, as another process may have started meanwhile.
    resume = plan_run(out, args.resume, args.force)
    if resume:
        check_data_fits(read_run_info(out), demos)
    with hold(out, "lga train"):
        resume = plan_run(out, args.resume, args.force)
        if args.resume and not resume:
            print(f"note: nothing to resume in {out} (no checkpoint yet); starting the run",
                  file=sys.stderr)
        result = train(demos, cfg, run_dir=out, resume=resume, monitor=label_monitor(demos),
                       progress=not args.quiet)
    last = result.metrics[-1]
    print(f"trained {cfg.method} ({cfg.preset}) for {len(result.metrics)} iterations into {out}: "
          + "  ".join(f"{k}={v:.4g}" for k, v in last.items() if k != "iteration"))
    if len(result.restart_evidence) > 1:
        print(f"restarts: log evidence {', '.join(f'{e:.1f}' for e in result.restart_evidence)} "
              f"after {cfg.restart_iterations} EM steps each; went on from restart {result.restart}")


def cmd_evaluate(args: argparse.Namespace) -> None:
    """`lga evaluate RUN`: Section 4's protocol in the run's environment (or --builtin-env),
    printed or as --json.

    Args:
        args: the parsed options of `lga evaluate`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.evaluation import evaluate
    from lga.runs import load_run, run_env

    _threads(args)
    run = load_run(args.run)
    if run.info["data"].get("source") == "kloppy":
        raise InputError(f"evaluate {args.run}: trained on tracking data (kloppy), which has no simulator "
                         "to score a policy in; measure role recovery with `lga infer RUN --data DATA` "
                         "and held-out movement with `python -m lga.sports.match` (docs/real-match.md)")
    env_config, expert_config = run_env(run, builtin=args.builtin_env)
    z, schedule = parse_retasking(args, env_config)
    check_dataset_size(args.episodes, env_config, "--episodes")  # what one rollout records
    result = evaluate(run.model, env_config, episodes=args.episodes, seed=args.seed, assignment=z,
                      expert_config=expert_config, schedule=schedule)
    result["run"] = str(args.run)
    result["method"] = run.config.method
    if args.json:
        print(json.dumps(json_safe(result), indent=2, allow_nan=False))
        return
    p, e = result["policy"], result["expert"]
    print(f"{run.config.method} on {args.episodes} {env_config.scenario} episodes (seed {args.seed})"
          + ("" if z is None else f", assignment {z}")
          + ("" if schedule is None else f", schedule {args.schedule}"))
    print(f"  normalised reward {result['normalised_reward']:.3f}   (vs zero action: "
          f"{result['normalised_vs_zero']:.3f})")
    print(f"  team reward {p['team_reward']:.2f}   expert {e['team_reward']:.2f}   random-init "
          f"{result['random_init']['team_reward']:.2f}   "
          f"zero action {result['zero_action']['team_reward']:.2f}")
    print(f"  success {p['success']:.3f} (expert {e['success']:.3f})   final distance "
          f"{p['final_distance']:.3f}   collisions/episode {p['collisions']:.2f}")


def cmd_infer(args: argparse.Namespace) -> None:
    """`lga infer RUN`: the run's goal weights lambda [M, H, N, K] on --data, saved as
    --out (.npz, key "posterior"), with the accuracy where the data has labels.

    Args:
        args: the parsed options of `lga infer`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    import numpy as np

    from lga.api import infer
    from lga.data.dataset import Demonstrations
    from lga.evaluation import assignment_accuracy
    from lga.io import atomic_write
    from lga.runs import check_data_fits, load_run

    _threads(args)
    run = load_run(args.run)
    if args.posterior is not None and run.config.method != "lga":
        raise InputError(f"--posterior: only lga has a posterior; this run is {run.config.method}")
    demos = Demonstrations.load(args.data)
    check_data_fits(run.info, demos)
    out = Path(args.out)
    check_new_file(out, args.force)
    lam = infer(run, demos, args.posterior)  # [M, H, N, K]
    cfg = run.config if args.posterior is None else apply(run.config, {"posterior": args.posterior})
    with atomic_write(out) as f:
        np.savez(f, posterior=lam.astype(np.float32))
    report: dict[str, Any] = {"out": str(out), "shape": list(lam.shape), "method": cfg.method}
    if cfg.method == "lga":
        report["posterior"] = cfg.posterior
    if demos.hidden_assignments is not None and demos.metadata.get("labels") == "lineup-roles":
        from lga.sports.roles import role_recovery, seen_argmax

        # the labels are lineup roles, the goals unmatched slots: roles recovered after a matching
        present = demos.present if demos.present is not None else np.ones(lam.shape[:3], dtype=bool)
        report["roles_recovered"] = role_recovery(seen_argmax(lam, present), demos.n_goals)["recovered"]
        report["roles"] = demos.n_agents
    elif demos.hidden_assignments is not None:
        report.update(assignment_accuracy(lam, demos.hidden_assignments, demos.step_mask()))
    if args.json:
        print(json.dumps(json_safe(report), indent=2, allow_nan=False))
    else:
        what = f"lga's posterior ({cfg.posterior})" if cfg.method == "lga" else f"{cfg.method}'s assignment"
        print(f"wrote {what} lambda {tuple(lam.shape)} to {out}")
        if "roles_recovered" in report:
            print(f"  lineup roles recovered (most frequent slot, slots matched to roles once): "
                  f"{report['roles_recovered']} of {report['roles']}; per-step accuracy is not "
                  "measurable (slots are not roles)")
        if "acc_step" in report:
            near = (f"   near switches {report['acc_near_switch']:.4f}" if "acc_near_switch" in report
                    else "")
            print(f"  assignment accuracy: per step {report['acc_step']:.4f}   "
                  f"per episode {report['acc_episode']:.4f}{near}")


def cmd_render(args: argparse.Namespace) -> None:
    """`lga render RUN`: a GIF of one episode of the run's decoder in its environment.

    Args:
        args: the parsed options of `lga render`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.plots.render import render_gif
    from lga.runs import load_run, run_env

    _threads(args)
    run = load_run(args.run)
    env_config, _ = run_env(run, builtin=args.builtin_env, what="render")
    z, schedule = parse_retasking(args, env_config)
    out = Path(args.out)
    check_new_file(out, args.force)
    options = {"assignment": z} if z is not None else {"schedule": schedule} if schedule else None
    render_gif(run.model, out, seed=args.seed, env_config=env_config, options=options)
    print(f"wrote {out}")
