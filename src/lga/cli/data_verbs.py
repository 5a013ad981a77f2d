"""The data verbs: `lga generate`, `record`, `export`, `import` and `inspect`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from lga.cli.common import (
    MAX_IMAGE_EPISODES,
    _threads,
    check_dataset_size,
    check_new_file,
    env_changes,
    scenario_env,
)
from lga.config import (
    EnvConfig,
    ExpertConfig,
    TrainConfig,
)
from lga.env.images import ImageView
from lga.errors import InputError
from lga.options import apply, given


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
    env_config = scenario_env(env_changes(args))
    expert_config = apply(ExpertConfig(), given(args, ExpertConfig))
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
