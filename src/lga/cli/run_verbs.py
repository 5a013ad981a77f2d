"""The run verbs: `lga train`, `evaluate`, `infer` and `render`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from lga.cli.common import _threads, check_dataset_size, check_new_file, json_safe, parse_retasking
from lga.config import (
    EM_METHODS,
    TrainConfig,
    preset_config,
)
from lga.errors import InputError
from lga.options import apply, given


def train_config(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The preset's configuration (or `base`, a resumed run's own) with every option the user
    gave applied on top.

    Args:
        args: the parsed options of `lga train`; sets torch's threads as a side effect.
        base: the configuration to start from; None: preset_config(--method, --preset).

    Returns:
        The TrainConfig, with the thread count resolved (--threads, else base's, else
        default_threads()).

    Raises:
        InputError: a value the config refuses.
    """
    if base is None:
        base = preset_config(args.method, args.preset or "default")
        changes = given(args, TrainConfig, skip=("method", "preset"))
        changes["threads"] = _threads(args)
    else:
        changes = given(args, TrainConfig, skip=("method", "preset"))
        for name in ("method", "preset"):  # given on a resume: must be the run's (config_difference says)
            if getattr(args, name, None) is not None:
                changes[name] = getattr(args, name)
        if args.threads is None:
            args.threads = base.threads
        changes["threads"] = _threads(args)
    return apply(base, changes)


def resumed_arguments(args: argparse.Namespace, out: Path) -> TrainConfig | None:
    """For `lga train --out RUN --resume` without --method or --data: the run's own configuration
    and dataset file (from its config.json), so the hint `lga inspect` prints works as it is.

    Args:
        args: the parsed options; args.data is set from the run where it was not given.
        out: the run folder.

    Returns:
        The run's TrainConfig to start from; None when --method was given (its preset is the base).

    Raises:
        InputError: --method or --data missing without --resume, or a run that cannot say them.
    """
    from lga.runs import read_run_info

    missing = [f for f, v in (("--method", args.method), ("--data", args.data)) if v is None]
    if not missing:
        return None  # the whole command: the preset and the options given, checked against the run
    if not args.resume:
        raise InputError(f"{' and '.join(missing)}: required to start a run (--resume continues the run "
                         f"in --out with its own)")
    if not (out / "config.json").is_file():
        raise InputError(f"--resume {out}: no run there to continue (no config.json); start it with "
                         f"`lga train --method ... --data ... --out {out}`")
    info = read_run_info(out)
    if args.data is None:
        path = info["data"].get("path")
        if not path:
            raise InputError(f"--data: the run in {out} does not record its dataset's file (trained by an "
                             "older lga); pass --data")
        if not Path(path).is_file():
            raise InputError(f"--data: the run was trained on {path}, which is not there now; pass --data "
                             "with the same dataset")
        args.data = path
    if args.method is not None:
        return None
    return TrainConfig.from_dict(info["train"])


def cmd_train(args: argparse.Namespace) -> None:
    """`lga train`: train a method on --data into the run folder --out (resuming or replacing it
    as --resume / --force say), holding the folder's lock, and print what it reached.
    """
    from lga.data.dataset import Demonstrations
    from lga.evaluation import label_monitor
    from lga.io import check_target
    from lga.lock import hold
    from lga.methods import make_method
    from lga.runs import check_data_fits, plan_run, read_run_info
    from lga.trainer import check_trainable, resolve_device, train

    out = Path(args.out)
    check_target(out, "--out")
    cfg = train_config(args, resumed_arguments(args, out))
    resolve_device(cfg.device)
    if args.tensorboard:
        from lga.monitoring import check_tensorboard, tensorboard_folder

        check_tensorboard()
        tensorboard_folder(out)
    demos = Demonstrations.load(args.data)
    check_trainable(demos)
    make_method(cfg, demos)  # what the method refuses (oracle without labels), before the folder is touched
    if demos.note():
        print(demos.note(), file=sys.stderr)
    # Decide before taking the lock, so a refusal leaves the folder as it was; decide again
    # holding it, as another process may have started meanwhile.
    resume = plan_run(out, args.resume, args.force)
    if resume:
        check_data_fits(read_run_info(out), demos)
    created = not out.exists()
    with hold(out, "lga train"):
        log = None
        try:
            resume = plan_run(out, args.resume, args.force)
            if args.resume and not resume:
                print(f"note: nothing to resume in {out} (no checkpoint yet); starting the run",
                      file=sys.stderr)
            if args.tensorboard:
                from lga.monitoring import TensorBoardLog

                log = TensorBoardLog(out)
            result = train(demos, cfg, run_dir=out, resume=resume, monitor=label_monitor(demos),
                           progress=not args.quiet, data_path=args.data, log=log)
        except BaseException:
            if created:
                discard_if_empty(out)
            raise
        finally:
            if log is not None:
                log.close()
    for line in training_report(result, cfg, out):
        print(line)


def discard_if_empty(run: Path) -> None:
    """Remove a run folder this command made that holds nothing but its lock file (a refused or
    failed start), so it is as it was: absent. Call it holding the lock.

    Args:
        run: the run folder.
    """
    from lga.io import temp_files
    from lga.lock import LOCK

    ours = {LOCK} | {p.name for p in temp_files(run)}
    try:
        if {p.name for p in run.iterdir()} <= ours:
            for name in ours:
                (run / name).unlink(missing_ok=True)
            run.rmdir()
    except OSError:
        pass  # something else appeared meanwhile, or the folder is not ours to remove: keep it


def training_report(result: Any, cfg: TrainConfig, out: Path) -> list[str]:
    """The closing lines of `lga train`: what training did and reached, in words, and what to do next.

    Args:
        result: the TrainResult.
        cfg: the configuration it ran.
        out: the run folder.

    Returns:
        Lines to print.
    """
    import math

    rows = result.metrics
    em_rows = [r for r in rows if not r.get("final_fit")]
    final_fit = len(rows) > len(em_rows)
    last = rows[-1]
    steps = len(em_rows)
    unit = "EM step" if cfg.method in EM_METHODS else "iteration"  # bc / oracle: a fixed assignment
    how = f"{steps} {unit}{'s' if steps != 1 else ''}"
    changed = em_rows[-1].get("changed", math.nan) if em_rows else math.nan
    if cfg.max_iterations is not None and math.isfinite(changed):
        settled = changed <= cfg.settle_tol and steps >= cfg.iterations
        how += (f" (the goals settled: {100 * changed:.2g} % changed in the last)" if settled else
                f" (the cap; {100 * changed:.2g} % of the goals still changed in the last)")
    if final_fit:
        how += f", then a final fit of {int(last['m_steps'])} decoder updates"
    parts = []
    if math.isfinite(last.get("log_evidence", math.nan)):
        parts.append(f"log evidence {last['log_evidence']:.6g}")
    if result.model.spec.discrete:
        loss = "the decoder's cross-entropy"
    elif cfg.method in ("bc", "oracle"):
        loss = "the mean action's squared error"
    elif final_fit:  # lga.trainer's final fit: "mean-mse"
        loss = "the final fit's: the mean action's squared error plus the std's negative log-likelihood"
    else:
        loss = "the decoder's negative log-likelihood"
    parts.append(f"objective {last['objective']:.4g} ({loss})")
    if math.isfinite(last.get("switch_rate", math.nan)):
        parts.append(f"goal switch rate {last['switch_rate']:.2g} per step")
    lines = [f"trained {cfg.method} ({cfg.preset} preset) into {out} in {how}, "
             f"{last.get('seconds', math.nan):.0f} s: " + ", ".join(parts)]
    if "acc_step" in last:
        lines.append(f"  assignment accuracy {last['acc_step']:.4f} per step, {last['acc_episode']:.4f} per "
                     "episode (against the dataset's hidden labels, for measurement only)")
    if len(result.restart_evidence) > 1:
        lines.append(f"  restarts: log evidence {', '.join(f'{e:.1f}' for e in result.restart_evidence)} "
                     f"after {cfg.restart_iterations} EM steps each; went on from restart {result.restart}")
    lines.append(f"next: lga evaluate {out}   (also: lga infer {out} --data DATA --out lam.npz, "
                 f"lga plot {out})")
    return lines


def cmd_evaluate(args: argparse.Namespace) -> None:
    """`lga evaluate RUN`: Section 4's protocol in the run's environment (or --builtin-env),
    printed or as --json.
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
          + ("" if schedule is None else f", schedule {_shown(args.schedule)}"))
    print(f"  normalised reward {result['normalised_reward']:.3f}   (vs zero action: "
          f"{result['normalised_vs_zero']:.3f})")
    print(f"  team reward {p['team_reward']:.2f}   expert {e['team_reward']:.2f}   random-init "
          f"{result['random_init']['team_reward']:.2f}   "
          f"zero action {result['zero_action']['team_reward']:.2f}")
    print(f"  success {p['success']:.3f} (expert {e['success']:.3f})   final distance "
          f"{p['final_distance']:.3f}   collisions/episode {p['collisions']:.2f}")


def _shown(text: str, most: int = 60) -> str:
    """An option's value as echoed: a long one cut, with its length."""
    return text if len(text) <= most else f"{text[:most - 20]}...({len(text)} characters)"


def cmd_infer(args: argparse.Namespace) -> None:
    """`lga infer RUN`: the run's goal weights lambda [M, H, N, K] on --data, saved as
    --out (.npz, key "posterior"), with the accuracy where the data has labels.
    """
    import numpy as np

    from lga.api import infer
    from lga.data.dataset import Demonstrations
    from lga.evaluation import CALIBRATION_BINS, assignment_accuracy
    from lga.io import atomic_write
    from lga.runs import check_data_fits, check_decoder_fits, load_run

    _threads(args)
    run = load_run(args.run)
    if args.posterior is not None and run.config.method != "lga":
        raise InputError(f"--posterior: only lga has a posterior; this run is {run.config.method}")
    demos = Demonstrations.load(args.data)
    check_data_fits(run.info, demos)
    check_decoder_fits(run.model.spec, demos)
    out = Path(args.out)
    check_new_file(out, args.force)
    if args.plot is not None and demos.hidden_assignments is None:
        raise InputError(f"--plot {args.plot}: the reliability diagram needs labels, and --data has "
                         "none; drop --plot or use a generated dataset")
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
    if args.plot is not None:
        from lga.plots.calibration import fig_reliability

        labels = demos.hidden_assignments
        assert labels is not None  # checked before anything was written
        report["plots"] = [str(p) for p in fig_reliability(lam, labels, args.plot, demos.step_mask())]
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
            print(f"  calibration of lambda: expected calibration error {report['ece']:.4f} "
                  f"(per step, {CALIBRATION_BINS} bins of max-prob confidence)")
        for path in report.get("plots", []):
            print(f"wrote {path}")


def cmd_render(args: argparse.Namespace) -> None:
    """`lga render RUN`: a GIF of one episode of the run's decoder in its environment."""
    from lga.plots.render import render_gif
    from lga.runs import load_run, run_env

    _threads(args)
    run = load_run(args.run)
    env_config, _ = run_env(run, builtin=args.builtin_env, what="render")
    z, schedule = parse_retasking(args, env_config)
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        raise InputError(f"--out {out}: render writes an animated GIF; give a name ending in .gif")
    check_new_file(out, args.force)
    options = {"assignment": z} if z is not None else {"schedule": schedule} if schedule else None
    render_gif(run.model, out, seed=args.seed, env_config=env_config, options=options)
    print(f"wrote {out}")
