"""Assignments given from outside: reset's options["assignment"] and schedules of re-tasking
("agent i heads for goal z_i from step t"), checked against the env and parsed from the CLI's
"STEP:Z,Z,...;STEP:..." text.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.errors import InputError

# A schedule: (first step, assignment [N] or [B, N]) pairs, in increasing step order.
Schedule = Sequence[tuple[int, Any]]



def check_assignment(z: torch.Tensor, n_goals: int, name: str) -> None:
    """Refuse an assignment [B, N] with an index outside [0, K) (agents may share a goal).

    Args:
        z: [B, N] (or [N]) long goal indices.
        n_goals: K.
        name: what z is, the start of the message ("options['schedule'] at step 12").

    Raises:
        ValueError: an index outside [0, K).
    """
    if not bool(((z >= 0) & (z < n_goals)).all()):
        raise ValueError(f"{name} must give each agent a goal index in [0, {n_goals})")


def batched(value: Any, shape: tuple[int, ...], name: str, dtype: torch.dtype) -> torch.Tensor:
    """`value` as a tensor of `shape`, broadcast from shape[1:] (one value for every episode)."""
    t = torch.as_tensor(np.asarray(value), dtype=dtype)
    if tuple(t.shape) == shape[1:]:
        t = t.expand(shape)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(t.shape)}; expected {shape[1:]} or {shape}")
    return t.clone()


def schedule_plan(schedule: Schedule, batch: int, config: EnvConfig,
                  what: str = "options['schedule']") -> torch.Tensor:
    """z^t of every step under a schedule  [H, B, N] long; a bad schedule is a ValueError
    whose message starts with `what`.

    Args:
        schedule: (step, assignment [N] or [B, N]) pairs; the steps are integers that start at
            0 and increase strictly within [0, H); each z holds until the next entry's step.
        batch: B episodes.
        config: the env (N, K, H).
        what: the schedule's name in the message.

    Returns:
        [H, B, N] long on the CPU, every index in [0, K).

    Raises:
        ValueError: not a list of pairs, empty, bad steps, or an assignment of the wrong shape
            or with an index outside [0, K).
    """
    n, k, h = config.n_agents, config.n_goals, config.horizon
    example = "e.g. [(0, [2, 0, 1]), (12, [0, 2, 1])]"
    try:
        entries = [(step, z) for step, z in schedule]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a list of (step, assignment) pairs, {example}") from None
    if not entries:
        raise ValueError(f"{what} is empty; give at least (0, assignment), {example}")
    steps = [s for s, _ in entries]
    if not all(isinstance(s, int | np.integer) and not isinstance(s, bool) for s in steps):
        raise ValueError(f"{what} steps {steps}: must be integers, {example}")
    if steps[0] != 0:
        raise ValueError(f"{what} starts at step {steps[0]}; its first entry must be at step 0")
    if any(b <= a for a, b in zip(steps, steps[1:], strict=False)) or not 0 <= steps[-1] < h:
        raise ValueError(f"{what} steps {steps}: must increase strictly and lie in [0, {h})")
    plan = torch.empty(h, batch, n, dtype=torch.long)
    ends = [*steps[1:], h]
    for (step, z), end in zip(entries, ends, strict=True):
        name = f"{what} at step {step}"
        z_b = batched(z, (batch, n), name, torch.long)
        check_assignment(z_b, k, name)
        plan[step:end] = z_b
    return plan


def parse_schedule(text: str, config: EnvConfig, flag: str = "--schedule") -> list[tuple[int, list[int]]]:
    """The schedule written "STEP:Z,Z,...;STEP:Z,..." (e.g. "0:2,0,1;12:0,2,1"), checked
    against `config`; bad text is an InputError naming the fix.

    Args:
        text: the option's value.
        config: the env it is for (N, K, H).
        flag: the option named in the message.

    Returns:
        [(step, [z_1, ..., z_N]), ...] as written, ready for reset's options["schedule"].

    Raises:
        InputError: unparsable text, a wrong number of goal indices, or what `schedule_plan`
            refuses.
    """
    example = "e.g. 0:2,0,1;12:0,2,1 (agents take goals 2,0,1 from step 0 and 0,2,1 from step 12)"
    shown = text if len(text) <= 60 else f"{text[:40]}...({len(text)} characters)"
    schedule: list[tuple[int, list[int]]] = []
    for part in text.split(";"):
        start, sep, goals = part.partition(":")
        try:
            if not sep:
                raise ValueError
            schedule.append((int(start), [int(v) for v in goals.split(",")]))
        except ValueError:
            raise InputError(f"{flag} {shown!r}: write STEP:GOAL,GOAL,...;STEP:..., {example}") from None
    for step, z in schedule:
        if len(z) != config.n_agents:
            raise InputError(f"{flag} {shown!r}: step {step} gives {len(z)} goal indices; give one per "
                             f"agent ({config.n_agents})")
    try:
        schedule_plan(schedule, 1, config, what="the schedule")
    except ValueError as e:
        raise InputError(f"{flag} {shown!r}: {str(e)[:200]}") from None
    return schedule
