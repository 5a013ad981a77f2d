"""The `lga` command line: generate, inspect, train, evaluate, infer, reproduce, plot, render, demo.

The options of each verb are derived from the configuration dataclasses (lga.options), so
every field has its help text, default and accepted range. `main` is the one error boundary:
bad input of any kind (an option, a file, the OS refusing a path) is one line on stderr naming
the field and the fix, exit code 2; Ctrl-C is one line with how to continue, exit code 130;
`--debug` (or LGA_DEBUG=1) adds the traceback.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
import time
import traceback
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import torch

from lga.config import (
    METHODS,
    PRESETS,
    EnvConfig,
    ExpertConfig,
    Posterior,
    TrainConfig,
    default_threads,
    preset_config,
    scenario_defaults,
)
from lga.env.images import ImageView
from lga.errors import InputError
from lga.options import SEED_MAX, add_fields, apply, given, in_range

# TrainConfig fields that are not the method's settings: set per verb, not by the grid.
RUN_FIELDS = ("method", "preset", "seed", "threads", "device")
SCHEDULE_HELP = ("re-task mid-episode: STEP:GOALS;STEP:GOALS, e.g. 0:2,0,1;12:0,2,1 (goals 2,0,1 from "
                 "step 0, 0,2,1 from step 12); overrides the scenario's own switching")


MAX_GENERATE = 1_000_000  # episodes one `lga generate` writes (and the size cap of lga.data.dataset)
MAX_IMAGE_EPISODES = 20_000  # with --obs image: 6 KiB per step of 3 agents, ~3 GiB in all
MAX_EVALUATE = 100_000  # episodes one evaluation rolls out at once
MAX_WORKERS = 256


def _int_at_least(name: str, low: int, high: int = 2**31 - 1) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text[:40]!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{name} must be at least {low}, got {value}")
        in_range(name, value, (low, high, False))
        return value
    return parse


def _seed(name: str = "--seed") -> Callable[[str], int]:
    return _int_at_least(name, 0, SEED_MAX)


def _threads(args: argparse.Namespace) -> int:
    threads = args.threads if args.threads is not None else default_threads()
    torch.set_num_threads(threads)
    return threads


def check_new_file(path: Path, force: bool, field: str = "--out") -> None:
    """Refuse to replace an existing file unless --force; a folder is never replaced; a path
    the file system cannot hold is refused before any work is done.

    Args:
        path: the output file.
        force: --force was given.
        field: the option named in the message.

    Raises:
        InputError: a path the file system cannot hold, a folder or other non-file there, or an
            existing file without force.
    """
    from lga.io import check_target

    check_target(path, field)
    if path.is_dir():
        raise InputError(f"{field} {path}: is a folder; give a file name")
    if path.exists() and not path.is_file():
        raise InputError(f"{field} {path}: not a regular file; give a file name")
    if path.exists() and not force:
        raise InputError(f"{field} {path}: file exists; pass --force to overwrite it")


def dataset_bytes(episodes: int, env: EnvConfig) -> int:
    """What a generated vector dataset's arrays take, exactly: observations, goals and positions
    over H + 1 steps (float32), actions (float32) and rewards (float32), assignments (int64),
    terminations and truncations (bool) over H.

    Args:
        episodes: M.
        env: the environment (N, K, H, obs_dim).

    Returns:
        Bytes: M ((H + 1) 4 (N D + 2 K + 2 N) + H N (2 4 + 4 + 8 + 2)).
    """
    n, k, h = env.n_agents, env.n_goals, env.horizon
    per_episode = (h + 1) * 4 * (n * env.obs_dim + 2 * k + 2 * n) + h * n * (2 * 4 + 4 + 8 + 2)
    return episodes * per_episode


def check_dataset_size(episodes: int, env: EnvConfig, field: str) -> None:
    """Refuse, before any work, a dataset (or rollout) larger than a dataset may hold.

    Args:
        episodes: M.
        env: the environment.
        field: the option named in the message ("--episodes").

    Raises:
        InputError: dataset_bytes over lga.data.dataset.MAX_DATA_BYTES.
    """
    from lga.data.dataset import MAX_DATA_BYTES, gib

    need = dataset_bytes(episodes, env)
    if need > MAX_DATA_BYTES:
        raise InputError(f"{field} {episodes}: {episodes} episodes of {env.horizon} steps with "
                         f"{env.n_agents} agents would take {gib(need)}, over the {gib(MAX_DATA_BYTES)} "
                         "a dataset may hold; use fewer episodes")


def json_safe(value: Any) -> Any:
    """`value` with NaN and infinities as null, so --json output is always valid JSON.

    Args:
        value: a JSON-able value: dicts, lists, tuples (become lists), numbers, strings.

    Returns:
        A copy with every non-finite float replaced by None.
    """
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


# ----------------------------------------------------------------------------------------- verbs


def cmd_generate(args: argparse.Namespace) -> None:
    """`lga generate`: expert demonstrations in lga's env (a scenario's recommended K and H where
    not given), written to --out and summarised.

    Args:
        args: the parsed options of `lga generate`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.data.generate import generate_demonstrations

    _threads(args)
    out = Path(args.out)
    check_new_file(out, args.force)
    changes = env_changes(args)
    # A scenario's recommended K and H (lga.config.scenario_defaults) where none are given.
    env_config = apply(EnvConfig(), {**scenario_defaults(changes.get("scenario", "static"),
                                                         changes.get("n_agents", EnvConfig.n_agents)),
                                     **changes})
    expert_config = apply(ExpertConfig(), given(args, ExpertConfig))
    if expert_config.noise < 0:
        raise InputError(f"--noise {expert_config.noise}: must be >= 0 (std of the action noise)")
    check_dataset_size(args.episodes, env_config, "--episodes")
    if args.obs == "image" and args.episodes > MAX_IMAGE_EPISODES:
        raise InputError(f"--episodes {args.episodes}: image datasets hold {ImageView.size ** 2 * 2} bytes "
                         f"per agent and step; give at most {MAX_IMAGE_EPISODES}")
    demos = generate_demonstrations(args.episodes, seed=args.seed, env_config=env_config,
                                    expert_config=expert_config, progress=not args.quiet, obs=args.obs)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


RECORD_ENVS = ("lga", "simple_spread_v3")


def cmd_record(args: argparse.Namespace) -> None:
    """Record demonstrations from a PettingZoo env through `lga.data.record`: lga's own env with the
    PD expert, or mpe2's simple_spread_v3 (discrete actions) with lga.data.spread's controller.

    Args:
        args: the parsed options of `lga record`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga import __version__
    from lga.data.record import record

    _threads(args)
    out = Path(args.out)
    check_new_file(out, args.force)
    if args.env == "lga":
        from lga.env.expert import PDExpert
        from lga.env.pettingzoo import ExpertPolicy, NavParallelEnv, nav_assignment, nav_goals, nav_positions

        changes = given(args, EnvConfig)
        env_config = apply(EnvConfig(), {**scenario_defaults(changes.get("scenario", "static"),
                                                             changes.get("n_agents", EnvConfig.n_agents)),
                                         **changes})
        expert_config = apply(ExpertConfig(), given(args, ExpertConfig))
        check_dataset_size(args.episodes, env_config, "--episodes")
        env = NavParallelEnv(env_config)
        policy: Any = ExpertPolicy(env, PDExpert(expert_config), noise=expert_config.noise)
        readers: dict[str, Any] = dict(positions_fn=nav_positions, assignments_fn=nav_assignment)
        goals: Any = nav_goals
        meta = {"env": env_config.to_dict(), "expert": {"name": "PDExpert", **expert_config.to_dict()},
                "noise": expert_config.noise}
    else:
        from lga.data.spread import SpreadController, agent_positions, landmarks, make_env

        n = args.n_agents if args.n_agents is not None else 3
        horizon = args.horizon if args.horizon is not None else 25
        noise = args.noise if args.noise is not None else 0.1
        if not 0 <= noise <= 1:
            raise InputError(f"--noise {noise}: simple_spread_v3's controller takes a uniform action "
                             "with this probability; use a value in [0, 1]")
        env = make_env(n_agents=n, horizon=horizon)
        policy = SpreadController(env, noise=noise)
        readers = dict(positions_fn=agent_positions, assignments_fn=policy.assignments)
        goals = landmarks
        meta = {"controller": {"name": "SpreadController", "noise": noise, "coast": policy.coast,
                               "deadband": policy.deadband}}
    meta["versions"] = {"lga": __version__, "numpy": __import__("numpy").__version__}
    demos = record(env, policy, goals, args.episodes, seed=args.seed, metadata=meta,
                   progress=not args.quiet, **readers)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


def cmd_export(args: argparse.Namespace) -> None:
    """A dataset as a Minari dataset, or as flat per-agent trajectories (lga.data.exchange).

    Args:
        args: the parsed options of `lga export`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.data.dataset import Demonstrations
    from lga.data.exchange import save_flat, to_minari

    demos = Demonstrations.load(args.data, field="DATA")
    if args.to == "minari":
        if not args.dataset_id:
            raise InputError("--dataset-id: --to minari needs the Minari id, e.g. lga/nav/expert-v0")
        to_minari(demos, args.dataset_id, root=args.minari_root, force=args.force)
        print(f"wrote Minari dataset {args.dataset_id} ({demos.n_episodes} episodes); load it with "
              f"minari.load_dataset({args.dataset_id!r})")
        return
    if not args.out:
        raise InputError("--out: --to flat needs the file to write (.npz)")
    out = Path(args.out)
    check_new_file(out, args.force)
    save_flat(demos, out)
    print(f"wrote {out}: {demos.n_episodes * demos.n_agents} per-agent trajectories")


def cmd_import(args: argparse.Namespace) -> None:
    """A Minari dataset laid out as `lga export --to minari` writes it, as an lga dataset file.

    Args:
        args: the parsed options of `lga import`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.data.exchange import from_minari

    out = Path(args.out)
    check_new_file(out, args.force)
    demos = from_minari(args.dataset, root=args.minari_root)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


def env_changes(args: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The EnvConfig fields the user gave; with --scaled-arena, the scaled arena's half-side and
    horizon for the given N (lga.env.navenv.scaled_arena) where --arena / --horizon are not given.

    Args:
        args: parsed options with EnvConfig's fields and --scaled-arena.
        skip: EnvConfig fields not to read.

    Returns:
        {field: value} for lga.options.apply.
    """
    from lga.env.navenv import scaled_arena

    changes = given(args, EnvConfig, skip=skip)
    if args.scaled_arena:
        changes = {**scaled_arena(changes.get("n_agents", EnvConfig.n_agents)), **changes}
    return changes


def cmd_inspect(args: argparse.Namespace) -> None:
    """`lga inspect FILE`: a dataset's summary, or a run folder's state (describe_run).

    Args:
        args: the parsed options of `lga inspect`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.data.dataset import Demonstrations

    path = Path(args.file)
    if path.is_dir():
        print(describe_run(path))
        return
    print(Demonstrations.load(path, field="FILE").summary())


def describe_run(run: Path) -> str:
    """One line on a run folder: its state (empty, running, interrupted, finished) and what it is.

    Args:
        run: a folder.

    Returns:
        The line: state, how to continue, method and preset, and the data's size and checksum.

    Raises:
        InputError: a folder that is neither running nor has a config.json, or a damaged run.
    """
    from lga.lock import owner
    from lga.runs import CONFIG, INTERRUPTED, RUNNING, read_metrics, read_run_info, run_state

    state = run_state(run)
    if state == RUNNING:
        pid, what = owner(run)
        return f"{run}: running (PID {pid}, {what})"
    if not (run / CONFIG).is_file():
        raise InputError(f"FILE {run}: is a folder but neither a run nor a dataset; give a dataset "
                         "file or a run folder")
    info = read_run_info(run)
    cfg = TrainConfig.from_dict(info["train"])
    data = info["data"]
    done = len(read_metrics(run)) if state == INTERRUPTED else None
    hint = {"empty": " (stopped before its first checkpoint; `lga train` starts it again)",
            "interrupted": f" at iteration {done} of {cfg.iterations} (continue with `lga train "
                           f"--out {run} --resume`)"}.get(state, "")
    return (f"{run}: {state}{hint}: {cfg.method} ({cfg.preset} preset), data {data.get('episodes')} "
            f"episodes N={data['n_agents']} K={data['n_goals']} sha256 {data['sha256'][:12]}")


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
    from lga.evaluate import label_monitor
    from lga.io import check_target
    from lga.lock import hold
    from lga.runs import check_data_fits, plan_run, read_run_info
    from lga.train import check_trainable, resolve_device, train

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


def parse_assignment(text: str | None, n_agents: int, n_goals: int) -> list[int] | None:
    """The --assignment option: one goal index per agent, comma-separated ("2,0,1").

    Args:
        text: the option's value, or None.
        n_agents: N.
        n_goals: K.

    Returns:
        [z_1, ..., z_N], or None when not given.

    Raises:
        InputError: not integers, not distinct, outside [0, K), or not N of them.
    """
    if text is None:
        return None
    try:
        z = [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--assignment {text!r}: give goal indices separated by commas, "
                         "e.g. 2,0,1") from None
    if len(set(z)) != len(z) or min(z) < 0 or max(z) >= n_goals:
        raise InputError(f"--assignment {text!r}: need distinct goal indices in [0, {n_goals})")
    if len(z) != n_agents:
        raise InputError(f"--assignment {text!r}: give one goal index per agent ({n_agents})")
    return z


def parse_retasking(args: argparse.Namespace, env_config: EnvConfig) -> tuple[Any, Any]:
    """(assignment, schedule) from --assignment / --schedule, checked against the env.

    Args:
        args: parsed options with --assignment and --schedule.
        env_config: the environment they re-task.

    Returns:
        (assignment [N] or None, schedule [(step, [N]), ...] or None).

    Raises:
        InputError: both given, or either invalid.
    """
    from lga.env.scenarios import parse_schedule

    if args.assignment is not None and args.schedule is not None:
        raise InputError("--assignment and --schedule: give one (a schedule's first entry is the "
                         "assignment from step 0)")
    z = parse_assignment(args.assignment, env_config.n_agents, env_config.n_goals)
    schedule = None if args.schedule is None else parse_schedule(args.schedule, env_config)
    return z, schedule


def cmd_evaluate(args: argparse.Namespace) -> None:
    """`lga evaluate RUN`: Section 4's protocol in the run's environment (or --builtin-env),
    printed or as --json.

    Args:
        args: the parsed options of `lga evaluate`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.evaluate import evaluate
    from lga.runs import load_run, run_env

    _threads(args)
    run = load_run(args.run)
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

    from lga.data.dataset import Demonstrations
    from lga.evaluate import assignment_accuracy
    from lga.io import atomic_write
    from lga.methods import inferred_assignment
    from lga.runs import check_data_fits, load_run

    _threads(args)
    run = load_run(args.run)
    cfg = run.config
    if args.posterior is not None:
        if cfg.method != "lga":
            raise InputError(f"--posterior: only lga has a posterior; this run is {cfg.method}")
        cfg = apply(cfg, {"posterior": args.posterior})
    demos = Demonstrations.load(args.data)
    check_data_fits(run.info, demos)
    out = Path(args.out)
    check_new_file(out, args.force)
    lam = inferred_assignment(run.model, cfg, demos, run.method_state)  # [M, H, N, K]
    with atomic_write(out) as f:
        np.savez(f, posterior=lam.astype(np.float32))
    report: dict[str, Any] = {"out": str(out), "shape": list(lam.shape), "method": cfg.method}
    if cfg.method == "lga":
        report["posterior"] = cfg.posterior
    if demos.hidden_assignments is not None:
        report.update(assignment_accuracy(lam, demos.hidden_assignments, demos.step_mask()))
    if args.json:
        print(json.dumps(json_safe(report), indent=2, allow_nan=False))
    else:
        what = f"lga's posterior ({cfg.posterior})" if cfg.method == "lga" else f"{cfg.method}'s assignment"
        print(f"wrote {what} lambda {tuple(lam.shape)} to {out}")
        if "acc_step" in report:
            near = (f"   near switches {report['acc_near_switch']:.4f}" if "acc_near_switch" in report
                    else "")
            print(f"  assignment accuracy: per step {report['acc_step']:.4f}   "
                  f"per episode {report['acc_episode']:.4f}{near}")


def grid_configs(args: argparse.Namespace) -> list[Any]:
    """The grids to run: the paper's, the quick one or a suite's, with the user's options applied.

    Args:
        args: the parsed options of `lga reproduce`.

    Returns:
        The GridConfigs, in order.
    """
    from lga.experiments.grid import QUICK, SUITES, GridConfig

    if args.suite is not None:
        return [grid_config(args, base) for base in SUITES[args.suite]]
    return [grid_config(args, QUICK if args.quick else GridConfig())]


def grid_config(args: argparse.Namespace, base: Any) -> Any:
    """One grid: `base` with the grid options, environment fields and training overrides given.

    Args:
        args: the parsed options of `lga reproduce`.
        base: a GridConfig (paper's, QUICK or a suite's).

    Returns:
        The GridConfig.

    Raises:
        InputError: a value a config refuses (checked before anything is written).
    """
    from lga.experiments.grid import GridConfig

    changes = given(args, GridConfig, skip=("overrides", "env"))
    env = env_changes(args, skip=("scenario",))
    if env:
        changes["env"] = {**base.env, **env}
    overrides = given(args, TrainConfig, skip=RUN_FIELDS)
    if overrides:
        model = overrides.pop("model", None)
        if model:
            overrides["model"] = apply(TrainConfig().model, model)
        changes["overrides"] = overrides
        apply(TrainConfig(), overrides)  # refuse a bad value before anything is written
    return apply(base, changes)


def cmd_reproduce(args: argparse.Namespace) -> None:
    """`lga reproduce`: run the grid(s) into --out, print the summary table and, unless
    --no-plot, write the figures.

    Args:
        args: the parsed options of `lga reproduce`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.experiments.runner import reproduce
    from lga.experiments.tables import markdown_table, summarise

    grids = grid_configs(args)
    for grid in grids:
        for scenario in grid.scenarios:
            check_dataset_size(max(grid.demos), grid.env_config(scenario), "--demos")
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    for grid in grids:
        records = reproduce(args.out, grid, backend=args.backend, workers=args.workers,
                            address=args.address, progress=not args.quiet)
    print(markdown_table(summarise(records)))
    print(f"{len(records)} cells in {args.out}/results.csv ({time.perf_counter() - t0:.0f} s this run)")
    if not args.no_plot:
        from lga.plots.figures import plot_all

        for path in plot_all(args.out):
            print(f"wrote {path}")


def cmd_plot(args: argparse.Namespace) -> None:
    """`lga plot RESULTS`: the figures of a results folder (lga.plots.figures.plot_all).

    Args:
        args: the parsed options of `lga plot`.

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    from lga.plots.figures import plot_all

    for path in plot_all(args.results, args.out):
        print(f"wrote {path}")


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


def cmd_demo(args: argparse.Namespace) -> None:
    """The main job on its embedded default: the quick grid, its table and the figures.

    Args:
        args: the parsed options of `lga demo` (--out and --workers).

    Raises:
        InputError: bad options or files (main prints it on one line and exits 2).
    """
    cmd_reproduce(build_parser().parse_args(
        ["reproduce", "--quick", "--out", args.out, "--workers", str(args.workers)]))


# ---------------------------------------------------------------------------------------- parser


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2), like every other bad-input error here."""

    def error(self, message: str) -> NoReturn:
        """Print the usage error on one line and exit 2 (argparse's default adds the usage).

        Args:
            message: argparse's message.
        """
        self.exit(2, f"{self.prog}: error: {message}\n")


def _threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_int_at_least("--threads", 1, 256), default=None,
                   help="torch CPU threads (default: OMP_NUM_THREADS if set, else 1; "
                        f"now {default_threads()})")


def _scaled_arena_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scaled-arena", action="store_true",
                   help="many agents: arena half-side and horizon grow as sqrt(N / 3) (stored as the "
                        "numbers; --arena / --horizon given explicitly win)")


def _builtin_env_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--builtin-env", action="store_true",
                   help="use lga's navigation env (with the run's N and K) for a run whose data came "
                        "from elsewhere")


class _Subparsers(argparse._SubParsersAction):
    """Every verb also takes --debug (as `lga --debug VERB` does)."""

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        parser = super().add_parser(name, **kwargs)
        _debug_option(parser)
        return parser


def _debug_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of an error (also: LGA_DEBUG=1)")


def build_parser() -> argparse.ArgumentParser:
    """The `lga` parser: one subcommand per verb, each with its options (many derived from the
    config dataclasses) and `func` set to its cmd_* function.

    Returns:
        The parser.
    """
    p = Parser(prog="lga", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _debug_option(p)
    p.register("action", "parsers", _Subparsers)
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    g = sub.add_parser("generate", help="write expert demonstrations to a dataset file")
    g.add_argument("--episodes", type=_int_at_least("--episodes", 1, MAX_GENERATE), default=500,
                   help=f"number of demonstrations M, at most {MAX_GENERATE} (default: 500)")
    g.add_argument("--seed", type=_seed(), default=0, help="dataset seed (default: 0)")
    g.add_argument("--out", required=True, help="dataset file to write (.npz)")
    g.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.add_argument("--obs", choices=("vector", "image"), default="vector",
                   help="vector: lga's observation (default); image: each agent's egocentric "
                        f"{ImageView.size}x{ImageView.size} view of the other agents and the arena "
                        "edge (never the landmarks) with its velocity beside it; at most "
                        f"{MAX_IMAGE_EPISODES} episodes")
    _threads_option(g)
    _scaled_arena_option(g)
    add_fields(g.add_argument_group("environment"), EnvConfig)
    add_fields(g.add_argument_group("expert"), ExpertConfig)
    g.set_defaults(func=cmd_generate)

    rc = sub.add_parser("record", help="record demonstrations from a PettingZoo env (lga.data.record)")
    rc.add_argument("--env", required=True, choices=RECORD_ENVS,
                    help="lga: lga's env (PettingZoo adapter) with the PD expert; simple_spread_v3: mpe2's, "
                         "discrete actions, lga.data.spread's scripted controller (needs mpe2)")
    rc.add_argument("--episodes", type=_int_at_least("--episodes", 1, MAX_GENERATE), default=500,
                    help=f"number of demonstrations M, at most {MAX_GENERATE} (default: 500)")
    rc.add_argument("--seed", type=_seed(), default=0, help="recording seed (default: 0)")
    rc.add_argument("--out", required=True, help="dataset file to write (.npz)")
    rc.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    rc.add_argument("--quiet", action="store_true", help="no progress bar")
    _threads_option(rc)
    add_fields(rc.add_argument_group("environment (lga; simple_spread_v3 reads --agents, --horizon)"),
               EnvConfig)
    add_fields(rc.add_argument_group("expert (lga; simple_spread_v3 reads --noise: the chance of a "
                                     "uniform action, default 0.1)"), ExpertConfig)
    rc.set_defaults(func=cmd_record)

    ex = sub.add_parser("export", help="write a dataset as a Minari dataset or flat per-agent trajectories")
    ex.add_argument("data", metavar="DATA", help="dataset file (format 2)")
    ex.add_argument("--to", required=True, choices=("minari", "flat"),
                    help="minari: a Minari dataset (the joint Dict of the agents; needs lga[minari]); "
                         "flat: one trajectory per (episode, agent) in a .npz (imitation's fields)")
    ex.add_argument("--dataset-id", default=None, help="minari: the dataset id, e.g. lga/nav/expert-v0")
    ex.add_argument("--minari-root", default=None,
                    help="minari: the datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets)")
    ex.add_argument("--out", default=None, help="flat: the .npz to write")
    ex.add_argument("--force", action="store_true", help="replace an existing dataset or file")
    ex.set_defaults(func=cmd_export)

    im = sub.add_parser("import", help="read a Minari dataset (as lga export writes it) into a dataset file")
    im.add_argument("dataset", metavar="DATASET", help="the Minari dataset id")
    im.add_argument("--from", dest="source", required=True, choices=("minari",), help="where from")
    im.add_argument("--minari-root", default=None,
                    help="the datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets)")
    im.add_argument("--out", required=True, help="dataset file to write (.npz)")
    im.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    im.set_defaults(func=cmd_import)

    i = sub.add_parser("inspect", help="print a summary of a dataset file")
    i.add_argument("file")
    i.set_defaults(func=cmd_inspect)

    t = sub.add_parser("train", help="train a policy on a dataset")
    t.add_argument("--method", required=True, choices=METHODS, help="learning method")
    t.add_argument("--preset", default="default", choices=PRESETS,
                   help="named defaults the options below change (default: default; paper = Appendix C)")
    t.add_argument("--data", required=True, help="dataset file (lga generate, or your own)")
    t.add_argument("--out", required=True, help="run folder")
    how = t.add_mutually_exclusive_group()
    how.add_argument("--resume", action="store_true", help="continue an interrupted run")
    how.add_argument("--force", action="store_true", help="replace an existing run")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    _threads_option(t)
    add_fields(t.add_argument_group("training (defaults of lga's default preset)"), TrainConfig,
               defaults=preset_config("lga"), skip=("method", "preset", "threads"),
               also=("paper preset", preset_config("lga", "paper")))
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="roll a trained policy out (Section 4 protocol)")
    e.add_argument("run", help="run folder")
    e.add_argument("--episodes", type=_int_at_least("--episodes", 1, MAX_EVALUATE), default=100,
                   help=f"evaluation episodes, at most {MAX_EVALUATE} (default: 100)")
    e.add_argument("--seed", type=_seed(), default=0, help="episode seed (default: 0)")
    e.add_argument("--assignment", help="re-task: goal index per agent, e.g. 2,0,1")
    e.add_argument("--schedule", help=SCHEDULE_HELP)
    e.add_argument("--json", action="store_true", help="print the full result as JSON")
    _builtin_env_option(e)
    _threads_option(e)
    e.set_defaults(func=cmd_evaluate)

    f = sub.add_parser("infer", help="write the posterior over goals for every step of a dataset")
    f.add_argument("run", help="run folder")
    f.add_argument("--data", required=True, help="dataset file")
    f.add_argument("--out", required=True, help="file for lambda [M, H, N, K] (.npz)")
    f.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    f.add_argument("--json", action="store_true", help="print the report as JSON")
    f.add_argument("--posterior", choices=typing.get_args(Posterior), default=None,
                   help="lga: the E-step to use instead of the run's own")
    _threads_option(f)
    f.set_defaults(func=cmd_infer)

    from lga.experiments.grid import GridConfig

    r = sub.add_parser("reproduce", help="run the paper's grid (Fig. 2) and write results and figures")
    r.add_argument("--out", required=True, help="results folder; finished cells there are skipped")
    r.add_argument("--quick", action="store_true",
                   help="a reduced grid, minutes on a laptop (100 and 500 demos, seeds 0,1,2)")
    r.add_argument("--suite", choices=("dynamic",), default=None,
                   help="dynamic: every scenario x oracle, bc, hard-em (per step and Viterbi), lga with "
                        "each posterior at 500 demonstrations, and 20 / 50 on the static task")
    r.add_argument("--backend", default="local", choices=("local", "ray"), help="(default: local)")
    r.add_argument("--workers", type=_int_at_least("--workers", 1, MAX_WORKERS), default=1,
                   help="parallel cells, local processes or ray CPUs (default: 1)")
    r.add_argument("--address", default=None, help="ray: join this cluster instead of starting one")
    r.add_argument("--no-plot", action="store_true", help="skip the figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_fields(r.add_argument_group("grid"), GridConfig, skip=("overrides", "env"))
    _scaled_arena_option(r)
    add_fields(r.add_argument_group("environment of every dataset"), EnvConfig, skip=("scenario",))
    add_fields(r.add_argument_group("training of every cell (defaults of lga's default preset)"),
               TrainConfig, defaults=preset_config("lga"), skip=RUN_FIELDS,
               also=("paper preset", preset_config("lga", "paper")))
    r.set_defaults(func=cmd_reproduce)

    pl = sub.add_parser("plot", help="draw Fig. 2, Fig. 3 and the assignment figure from a results folder")
    pl.add_argument("results", help="results folder of lga reproduce")
    pl.add_argument("--out", default=None, help="figure folder (default RESULTS/figures)")
    pl.set_defaults(func=cmd_plot)

    rd = sub.add_parser("render", help="an animated GIF of one rollout of a trained run")
    rd.add_argument("run", help="run folder")
    rd.add_argument("--out", required=True, help="GIF file to write")
    rd.add_argument("--seed", type=_seed(), default=0, help="scene seed (default: 0)")
    rd.add_argument("--assignment", default=None, help="re-task: goal index per agent, e.g. 2,0,1")
    rd.add_argument("--schedule", default=None, help=SCHEDULE_HELP)
    rd.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    _builtin_env_option(rd)
    _threads_option(rd)
    rd.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="the main job on an embedded default (the quick grid)")
    d.add_argument("--out", default="runs/demo", help="results folder (default: runs/demo)")
    d.add_argument("--workers", type=_int_at_least("--workers", 1, MAX_WORKERS), default=2,
                   help="parallel cells (default: 2)")
    d.set_defaults(func=cmd_demo)
    return p


# ------------------------------------------------------------------------------- error boundary

_OS_FIX = {
    errno.ENOSPC: "the disk is full; free space or write elsewhere",
    errno.EDQUOT: "the disk quota is used up; free space or write elsewhere",
    errno.EFBIG: "the file is larger than this file system or the process's limit (ulimit -f) takes; "
                 "write elsewhere",
    errno.EACCES: "permission denied; choose a location you may use",
    errno.EPERM: "not permitted; choose a location you may use",
    errno.EROFS: "the file system is read-only; write elsewhere",
    errno.ENAMETOOLONG: "a name in the path is too long (most file systems take 255 bytes); shorten it",
    errno.ENOTDIR: "a part of the path is a file, not a folder; fix the path",
    errno.EISDIR: "is a folder; give a file name",
    errno.ENOENT: "no such file or folder; check the path",
    errno.EEXIST: "already exists; choose another name",
    errno.ELOOP: "too many symbolic links; fix the path",
    errno.EIO: "input/output error; check the disk",
}
_INTERRUPTED = {
    "train": "the last checkpoint is kept; continue with the same command and --resume",
    "reproduce": "finished cells are kept; run the same command again to continue",
    "demo": "finished cells are kept; run the same command again to continue",
    "generate": "nothing was written; run it again",
    "record": "nothing was written; run it again",
    "import": "nothing was written; run it again",
    "infer": "nothing was written; run it again",
    "render": "nothing was written; run it again",
    "plot": "figures already written are complete; run it again for the rest",
}


def _field_of(args: argparse.Namespace, filename: str | None) -> str:
    """The option (or argument) whose path holds `filename`, for an OS error's message."""
    if not filename:
        return ""
    target = Path(filename).absolute()
    for dest, label in (("out", "--out"), ("data", "--data"), ("run", "RUN"), ("file", "FILE"),
                        ("results", "RESULTS")):
        value = getattr(args, dest, None)
        if value:
            given_path = Path(value).absolute()
            if target == given_path or given_path in target.parents or target in given_path.parents:
                return label + " "
    return ""


def os_error_message(e: OSError, args: argparse.Namespace) -> str:
    """The one-line message of an OSError: the option the path came from, the OS's words and,
    for known errnos, the fix.

    Args:
        e: the error.
        args: the parsed options (to name the option a path belongs to, and the verb).

    Returns:
        The message, for `train` with a note that finished files are intact.
    """
    fix = _OS_FIX.get(e.errno or 0, "")
    what = e.strerror or type(e).__name__
    name = e.filename if isinstance(e.filename, str) else None
    text = f"{_field_of(args, name)}{name}: {what}" if name else what
    if fix and fix.split(";")[0] not in what.lower():
        text += f"; {fix}"
    if args.command == "train":
        text += "; no finished file was damaged (continue with --resume once fixed)"
    return text


def _one_line(text: str) -> str:
    return " ".join(text.split())


def main(argv: Sequence[str] | None = None) -> int:
    """The `lga` command: parse, run the verb, and turn every failure into one line on stderr.

    Args:
        argv: the arguments after the program name; None: sys.argv[1:].

    Returns:
        The exit code: 0, 2 for bad input (and usage errors, OS errors, out of memory), 130 for
        Ctrl-C, 141 for a closed pipe, 1 for a bug.
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed its one-line error or the help
        return int(e.code or 0)
    debug = getattr(args, "debug", False) or os.environ.get("LGA_DEBUG", "") not in ("", "0")
    verb = args.command

    def fail(code: int, message: str) -> int:
        if debug:
            traceback.print_exc()
        print(f"lga {verb}: {message}", file=sys.stderr)
        return code

    try:
        args.func(args)
        sys.stdout.flush()
    except InputError as e:
        return fail(2, f"error: {_one_line(str(e))}")
    except KeyboardInterrupt:
        hint = _INTERRUPTED.get(verb, "nothing was changed")
        return fail(130, f"interrupted; {hint}")
    except BrokenPipeError:  # the reader went away (`lga inspect f | head -1`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        if debug:
            traceback.print_exc()
        return 128 + 13  # as a process ended by SIGPIPE
    except OSError as e:
        return fail(2, f"error: {_one_line(os_error_message(e, args))}")
    except MemoryError:
        return fail(2, "error: not enough memory for this; use fewer episodes, agents or a smaller model")
    except Exception as e:  # a bug: still one line, the traceback with --debug
        return fail(1, f"internal error ({type(e).__name__}: {_one_line(str(e))[:200]}); this is a bug "
                       "in lga: rerun with --debug for the traceback and report it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
