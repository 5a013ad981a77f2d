"""What the verbs share: option parsers with ranges, thread setup, output checks, dataset size
arithmetic, the environment options, JSON output.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lga.config import SEED_MAX, EnvConfig, Range, default_threads, scenario_config
from lga.errors import InputError
from lga.options import given, in_range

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
        in_range(name, value, Range(low, high))
        return value
    return parse


def _positive(name: str, high: float = 1e6) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text[:40]!r}") from None
        if not math.isfinite(value) or not 0 < value <= high:
            raise argparse.ArgumentTypeError(f"{name} must be > 0 and <= {high:g}, got {text[:40]}")
        return value
    return parse


def _seed(name: str = "--seed") -> Callable[[str], int]:
    return _int_at_least(name, 0, SEED_MAX)


def _threads(args: argparse.Namespace) -> int:
    import torch  # here, not at the top: parsing the command line (and --help) imports no torch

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
    """What a generated vector dataset's arrays take, exactly (episode_bytes of its env).

    Args:
        episodes: M.
        env: the environment (N, K, H, obs_dim).

    Returns:
        Bytes: M ((H + 1) 4 (N D + 2 K + 2 N) + H N (2 4 + 4 + 8 + 2)).
    """
    return episodes * episode_bytes(env.n_agents, env.n_goals, env.horizon, env.obs_dim)


def episode_bytes(n: int, k: int, h: int, obs_dim: int) -> int:
    """What one recorded episode's arrays take: observations, goals and positions over H + 1
    steps (float32), actions (two float32 or one int64) and rewards (float32), assignments
    (int64), terminations and truncations (bool) over H.

    Args:
        n: N agents.
        k: K goals.
        h: H steps.
        obs_dim: D, the width of one agent's observation.

    Returns:
        Bytes: (H + 1) 4 (N D + 2 K + 2 N) + H N (2 4 + 4 + 8 + 2).
    """
    return (h + 1) * 4 * (n * obs_dim + 2 * k + 2 * n) + h * n * (2 * 4 + 4 + 8 + 2)


def check_dataset_size(episodes: int, env: EnvConfig, field: str) -> None:
    """Refuse, before any work, a dataset (or rollout) larger than a dataset may hold.

    Args:
        episodes: M.
        env: the environment.
        field: the option named in the message ("--episodes").

    Raises:
        InputError: dataset_bytes over lga.data.dataset.MAX_DATA_BYTES.
    """
    check_episodes_size(episodes, env.n_agents, env.n_goals, env.horizon, env.obs_dim, field)


def check_episodes_size(episodes: int, n: int, k: int, h: int, obs_dim: int, field: str) -> None:
    """Refuse, before any work, M episodes (episode_bytes each) larger than a dataset may hold.

    Args:
        episodes: M.
        n: N agents.
        k: K goals.
        h: H steps.
        obs_dim: D.
        field: the option named in the message ("--episodes").

    Raises:
        InputError: over lga.data.reader.MAX_DATA_BYTES.
    """
    from lga.data.reader import MAX_DATA_BYTES, gib

    need = episodes * episode_bytes(n, k, h, obs_dim)
    if need > MAX_DATA_BYTES:
        raise InputError(f"{field} {episodes}: {episodes} episodes of {h} steps with "
                         f"{n} agents would take {gib(need)}, over the {gib(MAX_DATA_BYTES)} "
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


def env_changes(args: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The EnvConfig fields the user gave; with --scaled-arena, the scaled arena's half-side and
    horizon for the given N (lga.env.arenas.scaled_arena) where --arena / --horizon are not given.

    Args:
        args: parsed options with EnvConfig's fields and --scaled-arena.
        skip: EnvConfig fields not to read.

    Returns:
        {field: value} for lga.options.apply.
    """
    from lga.env.arenas import scaled_arena

    changes = given(args, EnvConfig, skip=skip)
    if args.scaled_arena:
        changes = {**scaled_arena(changes.get("n_agents", EnvConfig.n_agents)), **changes}
    return changes


def parse_assignment(text: str | None, n_agents: int, n_goals: int) -> list[int] | None:
    """The --assignment option: one goal index per agent, comma-separated ("2,0,1").

    Args:
        text: the option's value, or None.
        n_agents: N.
        n_goals: K.

    Returns:
        [z_1, ..., z_N], or None when not given.

    Raises:
        InputError: not integers, outside [0, K), or not N of them.
    """
    if text is None:
        return None
    try:
        z = [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--assignment {text!r}: give goal indices separated by commas, "
                         "e.g. 2,0,1") from None
    if min(z) < 0 or max(z) >= n_goals:
        raise InputError(f"--assignment {text!r}: need goal indices in [0, {n_goals})")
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
    from lga.env.schedules import parse_schedule

    if args.assignment is not None and args.schedule is not None:
        raise InputError("--assignment and --schedule: give one (a schedule's first entry is the "
                         "assignment from step 0)")
    z = parse_assignment(args.assignment, env_config.n_agents, env_config.n_goals)
    schedule = None if args.schedule is None else parse_schedule(args.schedule, env_config)
    return z, schedule


def scenario_env(changes: dict[str, Any]) -> EnvConfig:
    """The environment the options describe: their scenario's recommended K and H
    (lga.config.scenario_config) where none are given; an invalid value is an InputError.
    """
    changes = dict(changes)
    try:
        return scenario_config(changes.pop("scenario", "static"), **changes)
    except (TypeError, ValueError) as e:
        raise InputError(str(e)) from None
