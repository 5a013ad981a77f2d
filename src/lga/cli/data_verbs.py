"""The data verbs: `lga generate`, `record`, `export`, `import` and `inspect`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from lga.cli.common import (
    MAX_IMAGE_EPISODES,
    _threads,
    check_dataset_size,
    check_episodes_size,
    check_new_file,
    env_changes,
    scenario_env,
)
from lga.config import (
    EnvConfig,
    ExpertConfig,
    TrainConfig,
)
from lga.errors import InputError
from lga.options import apply, given


def cmd_generate(args: argparse.Namespace) -> None:
    """`lga generate`: expert demonstrations in lga's env (a scenario's recommended K and H where
    not given), written to --out and summarised.
    """
    from lga.data.generate import generate_demonstrations

    _threads(args)
    out = Path(args.out)
    check_new_file(out, args.force)
    env_config = scenario_env(env_changes(args))
    expert_config = apply(ExpertConfig(), given(args, ExpertConfig))
    check_dataset_size(args.episodes, env_config, "--episodes")
    if args.obs == "image" and args.episodes > MAX_IMAGE_EPISODES:
        from lga.env.images import ImageView

        raise InputError(f"--episodes {args.episodes}: image datasets hold {ImageView.size ** 2 * 2} bytes "
                         f"per agent and step; give at most {MAX_IMAGE_EPISODES}")
    demos = generate_demonstrations(args.episodes, seed=args.seed, env_config=env_config,
                                    expert_config=expert_config, progress=not args.quiet, obs=args.obs)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


RECORD_ENVS = ("lga", "simple_spread_v3", "simple_spread_v4")
# `lga record` options of simple_spread_v4's partial observability -> its parallel_env arguments
V4_FLAGS = {"radius": "radius", "agent_neighbors": "num_agent_neighbors",
            "landmark_neighbors": "num_landmark_neighbors", "knn_mode": "knn_mode",
            "terminate_on_success": "terminate_on_success"}


def cmd_record(args: argparse.Namespace) -> None:
    """Record demonstrations from a PettingZoo env through `lga.data.record`: lga's own env with the
    PD expert, or mpe2's simple_spread (v3, or v4 with its partial observability; discrete
    actions) with lga.data.spread's controller.
    """
    from lga import __version__
    from lga.data.record import record

    _threads(args)
    out = Path(args.out)
    check_new_file(out, args.force)
    v4 = {arg: getattr(args, flag) for flag, arg in V4_FLAGS.items()
          if getattr(args, flag) not in (None, False)}
    if v4 and args.env != "simple_spread_v4":
        names = ", ".join("--" + f.replace("_", "-") for f, a in V4_FLAGS.items() if a in v4)
        raise InputError(f"{names}: partial observability is simple_spread_v4's (mpe2 1.2.0); use "
                         "--env simple_spread_v4")
    if args.env == "lga":
        from lga.env.expert import PDExpert
        from lga.env.pettingzoo import ExpertPolicy, NavParallelEnv, nav_assignment, nav_goals, nav_positions

        env_config = scenario_env(given(args, EnvConfig))
        expert_config = apply(ExpertConfig(), given(args, ExpertConfig))
        check_dataset_size(args.episodes, env_config, "--episodes")
        env = NavParallelEnv(env_config)
        policy: Any = ExpertPolicy(env, PDExpert(expert_config), noise=expert_config.noise)
        readers: dict[str, Any] = dict(positions_fn=nav_positions, assignments_fn=nav_assignment)
        goals: Any = nav_goals
        meta = {"env": env_config.to_dict(), "expert": {"name": "PDExpert", **expert_config.to_dict()},
                "noise": expert_config.noise}
    else:
        from lga.data.spread import SpreadController, agent_positions, landmarks, make_env, mpe2_version

        version = args.env.removeprefix("simple_spread_")
        n = args.n_agents if args.n_agents is not None else 3
        horizon = args.horizon if args.horizon is not None else 25
        noise = args.noise if args.noise is not None else 0.1
        if not 0 <= noise <= 1:
            raise InputError(f"--noise {noise}: {args.env}'s controller takes a uniform action "
                             "with this probability; use a value in [0, 1]")
        env = make_env(n_agents=n, horizon=horizon, version=version, **v4)
        obs_dim = math.prod(env.observation_space(env.possible_agents[0]).shape)
        check_episodes_size(args.episodes, n, n, horizon, obs_dim, "--episodes")
        policy = SpreadController(env, noise=noise)
        readers = dict(positions_fn=agent_positions, assignments_fn=policy.assignments)
        goals = landmarks
        meta = {"controller": {"name": "SpreadController", "noise": noise, "coast": policy.coast,
                               "deadband": policy.deadband},
                "mpe2": {"env": args.env, "mpe2": mpe2_version(), "options": v4}}
    meta["versions"] = {"lga": __version__, "numpy": __import__("numpy").__version__}
    demos = record(env, policy, goals, args.episodes, seed=args.seed, metadata=meta,
                   progress=not args.quiet, **readers)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


def cmd_export(args: argparse.Namespace) -> None:
    """A dataset as a Minari dataset, or as flat per-agent trajectories (lga.data.exchange)."""
    from lga.data.dataset import Demonstrations
    from lga.data.exchange import check_minari_root, save_flat, to_minari

    if args.to == "policy":
        export_run_policy(args)
        return
    if Path(args.data).is_dir():
        raise InputError(f"DATA {args.data}: is a folder; --to {args.to} exports a dataset file (a run's "
                         "policy is --to policy)")
    check_minari_root(args.minari_root)
    demos = Demonstrations.load(args.data, field="DATA")
    if args.to == "minari":
        if not args.dataset_id:
            raise InputError("--dataset-id: --to minari needs the Minari id, e.g. lga/nav/expert-v0")
        to_minari(demos, args.dataset_id, root=args.minari_root, force=args.force)
        load = f"minari.load_dataset({args.dataset_id!r})"
        if args.minari_root is not None:  # Minari finds it only through its environment variable
            import shlex

            root = shlex.quote(str(Path(args.minari_root).absolute()))
            load = f"MINARI_DATASETS_PATH={root} python -c \"import minari; {load}\""
        print(f"wrote Minari dataset {args.dataset_id} ({demos.n_episodes} episodes); load it with {load}")
        return
    if not args.out:
        raise InputError("--out: --to flat needs the file to write (.npz)")
    out = Path(args.out)
    check_new_file(out, args.force)
    save_flat(demos, out)
    print(f"wrote {out}: {demos.n_episodes * demos.n_agents} per-agent trajectories")


def export_run_policy(args: argparse.Namespace) -> None:
    """`lga export RUN --to policy --out policy.pt2`: lga.policy.export_policy.

    Args:
        args: the parsed options of `lga export`.

    Raises:
        InputError: no --out, not a run folder, or an existing --out without --force.
    """
    from lga.policy import export_policy

    if not args.out:
        raise InputError("--out: --to policy needs the file to write (.pt2)")
    out = Path(args.out)
    check_new_file(out, args.force)
    export_policy(args.data, out)
    print(f"wrote {out}: load it with torch alone, torch.export.load({str(out)!r}).module()(obs, goal, "
          "position) -> actions (lga.policy's docstring has the layout)")


def cmd_import(args: argparse.Namespace) -> None:
    """A Minari dataset laid out as `lga export --to minari` writes it, or one team of a kloppy
    tracking file (lga.sports.importer_cli), as an lga dataset file.
    """
    from lga.data.exchange import check_minari_root, from_minari

    check_minari_root(args.minari_root)
    out = Path(args.out)
    check_new_file(out, args.force)
    if args.source == "kloppy":
        from lga.sports.importer_cli import cmd_import_kloppy

        demos = cmd_import_kloppy(args)
    else:
        demos = from_minari(args.dataset, root=args.minari_root)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


def cmd_inspect(args: argparse.Namespace) -> None:
    """`lga inspect FILE`: a dataset's summary, or a run folder's state (describe_run)."""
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
    from lga.io import temp_files
    from lga.lock import LOCK, owner
    from lga.runs import CONFIG, EMPTY, INTERRUPTED, RUNNING, read_metrics, read_run_info, run_state

    state = run_state(run)
    if state == RUNNING:
        pid, what = owner(run)
        return f"{run}: running (PID {pid}, {what})"
    if not (run / CONFIG).is_file():
        names = {p.name for p in run.iterdir()}
        if state == EMPTY and LOCK in names and names <= {LOCK} | {p.name for p in temp_files(run)}:
            return (f"{run}: empty (a run stopped before it wrote anything, or a refused start); "
                    f"`lga train --method ... --data ... --out {run}` starts it")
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
