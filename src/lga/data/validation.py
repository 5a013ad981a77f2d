"""Checks of the arrays and metadata a dataset is built from: shapes, dtypes, finite values,
indices, episode ends; each refusal an InputError naming the array and the fix.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np

from lga.config import EnvConfig, ExpertConfig
from lga.errors import InputError
from lga.schema import of_dataclass, validate

LAYOUT = "see docs/dataset-format.md for the layout"


MAX_ACTIONS = 1_000_000  # discrete actions: the size of the action space, at most


METADATA_SCHEMA: dict[str, Any] = {
    "format_version": int, "sha256": str, "episodes": int, "seed": int, "noise": float,
    "n_actions": int, "arrays": {"*": {"shape": [int], "dtype": str}}, "evaluation_only": [str],
    "env": of_dataclass(EnvConfig), "expert": {**of_dataclass(ExpertConfig), "name": str},
    "versions": {"*": str},
}


def check_metadata(meta: Any, where: str = "metadata") -> dict[str, Any]:
    """Metadata of known fields with the right types (METADATA_SCHEMA) and at least one episode.

    Args:
        meta: the parsed metadata.json (or a user's metadata dict).
        where: its name in the error message.

    Returns:
        `meta` itself, unchanged, once it fits.

    Raises:
        InputError: a field of the wrong type, or episodes < 1.
    """
    fix = "fix the metadata (docs/dataset-format.md) or regenerate the dataset"
    validate(meta, METADATA_SCHEMA, where, fix)
    if "episodes" in meta and meta["episodes"] < 1:
        raise InputError(f"{where}: episodes={meta['episodes']} must be at least 1; {fix}")
    return meta


def check_env(meta: dict[str, Any]) -> None:
    """The metadata's env, where given, must be an environment lga can build (for evaluation).

    Args:
        meta: dataset metadata; its "env" entry, if any, is read as EnvConfig fields (fields
            EnvConfig does not know are ignored).

    Raises:
        InputError: EnvConfig refuses the values.
    """
    env = meta.get("env")
    if env:
        names = {f.name for f in fields(EnvConfig)}
        try:
            EnvConfig(**{k: v for k, v in env.items() if k in names})
        except (TypeError, ValueError) as e:
            raise InputError(f"metadata: env is not a valid environment ({e}); fix the metadata "
                             "or regenerate the dataset") from None


def check_array(name: str, value: Any, ndim: int | None = None) -> np.ndarray:
    """`value` as an array of `ndim` dimensions."""
    arr = np.asarray(value)
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}; {LAYOUT}")
    return arr


def check_floats(name: str, arr: np.ndarray) -> np.ndarray:
    """float32, C-ordered, every value finite after the cast."""
    if not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"{name}: expected floating-point values, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr.astype(np.float32, copy=False))
    if not np.all(np.isfinite(out)):  # after the cast: 1e300 in float64 is inf in float32
        raise InputError(f"{name}: contains NaN or infinite values (or values beyond float32's "
                         f"range, {np.finfo(np.float32).max:.2e}); drop or repair those steps")
    return out


def check_indices(name: str, arr: np.ndarray, what: str = "integer goal indices") -> np.ndarray:
    """Integer indices, as int64."""
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name}: expected {what}, got dtype {arr.dtype}")
    if arr.dtype == np.uint64 and arr.size and arr.max() > np.iinfo(np.int64).max:  # would wrap negative
        raise InputError(f"{name}: {what} up to {arr.max()} (dtype uint64); indices must be small "
                         "non-negative integers")
    return np.ascontiguousarray(arr.astype(np.int64, copy=False))


def check_flags(name: str, arr: np.ndarray) -> np.ndarray:
    """Booleans, one per step and agent."""
    if arr.dtype != np.bool_:
        raise InputError(f"{name}: expected booleans (one flag per step and agent), got dtype {arr.dtype}")
    return np.ascontiguousarray(arr)


def check_observations(value: Any) -> np.ndarray:
    """Per-agent observations: floats (as float32) or uint8 images, kept as uint8."""
    arr = check_array("observations", value)
    if arr.ndim < 4:
        raise InputError(f"observations: expected [M, H+1, N, *obs_shape] (4 or more dimensions), "
                         f"got shape {arr.shape}; {LAYOUT}")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"observations: expected floating-point values or uint8 images, got dtype "
                         f"{arr.dtype}")
    return check_floats("observations", arr)


def check_actions(value: Any) -> np.ndarray:
    """Continuous actions [M, H, N, A] as float32, or discrete action indices [M, H, N] as int64."""
    arr = check_array("actions", value)
    if arr.ndim == 3 and np.issubdtype(arr.dtype, np.integer):
        return check_indices("actions", arr, "integer action indices")
    if arr.ndim == 4:
        return check_floats("actions", arr)
    raise InputError(f"actions: expected continuous [M, H, N, A] floats or discrete [M, H, N] integer "
                     f"indices, got shape {arr.shape} of dtype {arr.dtype}; {LAYOUT}")


def check_shape(name: str, arr: np.ndarray | None, want: tuple[int, ...], meaning: str) -> None:
    """`arr` (where given) has the shape `want`."""
    if arr is not None and arr.shape != want:
        raise InputError(f"{name}: shape {arr.shape}, expected {want} ({meaning})")


def default_ends(m: int, h: int, n: int, lengths: np.ndarray | None,
                 terminations: np.ndarray | None) -> np.ndarray:
    """Truncations where none are given: every agent not terminated is truncated at its
    episode's last step  [M, H, N] bool.

    Args:
        m: episodes M.
        h: the horizon H.
        n: agents N.
        lengths: [M] steps of each episode; None: every episode has H.
        terminations: [M, H, N] bool; agents that terminate at their last step are not also
            truncated. None: none terminates.

    Returns:
        [M, H, N] bool, True at step lengths[m] - 1 (H - 1) for every agent not terminated.
    """
    last = np.full(m, h - 1) if lengths is None else lengths - 1
    trunc = np.zeros((m, h, n), dtype=bool)
    trunc[np.arange(m), last] = True
    if terminations is not None:
        trunc &= ~terminations
    return trunc


def zero_padding(arr: np.ndarray, lengths: np.ndarray, extra: int) -> np.ndarray:
    """`arr` [M, T, ...] with the steps from `lengths + extra` on set to zero (a copy, if any
    of them was not zero already); extra is 1 for arrays holding the final step.

    Args:
        arr: [M, T, ...] per-step array (T = H or H + 1).
        lengths: [M] steps of each episode.
        extra: steps kept past each length: 1 where arr holds the final observation (T = H + 1),
            0 otherwise.

    Returns:
        `arr` itself when its padding is already zero, else a zeroed copy.
    """
    pad = np.arange(arr.shape[1])[None, :] >= (lengths + extra)[:, None]  # [M, T]
    if not arr[pad].any():
        return arr
    out = arr.copy()
    out[pad] = 0
    return out


def check_ends(term: np.ndarray, trunc: np.ndarray, lengths: np.ndarray | None) -> None:
    """Every agent lives for its whole episode: none ends before the last step, all end there."""
    m, h, n = term.shape
    length = np.full(m, h) if lengths is None else lengths
    step = np.arange(h)[None, :, None]  # [1, H, 1]
    ended = term | trunc  # [M, H, N]
    early = ended & (step < length[:, None, None] - 1)
    if early.any():
        e, t, i = (int(x[0]) for x in np.nonzero(early))
        raise InputError(f"terminations/truncations: agent {i} of episode {e} ends at step {t}, before "
                         f"the episode's last step {length[e] - 1}; lga needs every agent live for its "
                         "whole episode: end the episode there (lengths) or drop the agent")
    late = ended & (step >= length[:, None, None])
    if late.any():
        e, t, _ = (int(x[0]) for x in np.nonzero(late))
        raise InputError(f"terminations/truncations: set at step {t} of episode {e}, past its length "
                         f"{length[e]} (padding steps carry no flags)")
    at_end = ended[np.arange(m), length - 1]  # [M, N]
    if not at_end.all():
        e, i = (int(x[0]) for x in np.nonzero(~at_end))
        raise InputError(f"terminations/truncations: agent {i} of episode {e} neither terminates nor is "
                         f"truncated at the episode's last step {length[e] - 1}; mark how it ended")
