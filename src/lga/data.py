"""Demonstration datasets: validation, the on-disk format (docs/dataset-format.md), loading.

A dataset holds M episodes of horizon H with N agents and K goals. The sub-goal assignment
that generated it, if known, is kept in `hidden_assignments`: it is for evaluation only, and
every learner receives `unlabeled()` data, a copy without it.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lga.errors import InputError
from lga.io import atomic_write

FORMAT_VERSION = 1
ARRAY_DTYPES = {
    "observations": np.float32,
    "actions": np.float32,
    "goals": np.float32,
    "rewards": np.float32,
    "assignments": np.int64,
}
REQUIRED = ("observations", "actions", "goals")
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed entry time: the same data gives the same bytes


def _checked(name: str, value: Any, ndim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim:
        raise InputError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}; "
                         "see docs/dataset-format.md for the layout")
    want = ARRAY_DTYPES[name]
    if want is np.int64:
        if not np.issubdtype(arr.dtype, np.integer):
            raise InputError(f"{name}: expected integer goal indices, got dtype {arr.dtype}")
    else:
        if not np.issubdtype(arr.dtype, np.floating):
            raise InputError(f"{name}: expected floating-point values, got dtype {arr.dtype}")
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name}: contains NaN or infinite values; drop or repair those steps")
    return np.ascontiguousarray(arr.astype(want, copy=False))


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Demonstrations:
    """Expert demonstrations; shapes with M episodes, H steps, N agents, K goals, D obs dims."""

    observations: np.ndarray  # [M, H, N, D] float32
    actions: np.ndarray  # [M, H, N, 2] float32
    goals: np.ndarray  # [M, H, K, 2] float32, G^t per step
    rewards: np.ndarray | None = None  # [M, H, N] float32
    hidden_assignments: np.ndarray | None = field(default=None, repr=False)  # [M, H, N] z^t, eval only
    metadata: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_arrays(cls, observations: Any, actions: Any, goals: Any,
                    assignments: Any = None, rewards: Any = None,
                    metadata: dict[str, Any] | None = None) -> Demonstrations:
        """Validate plain arrays (see docs/dataset-format.md) and wrap them."""
        obs = _checked("observations", observations, 4)
        act = _checked("actions", actions, 4)
        gl = _checked("goals", goals, 4)
        m, h, n, d = obs.shape
        k = gl.shape[2]
        if m < 1 or h < 1:
            raise InputError(f"observations: need at least one episode and one step, got shape {obs.shape}")
        if n < 2:
            raise InputError(f"observations: N={n} agents; a multi-agent dataset needs N >= 2")
        if k < 1:
            raise InputError(f"goals: K={k}; need at least one goal per step")
        if d != 4 + 2 * (n - 1):
            raise InputError(f"observations: last dimension is {d}, expected 4 + 2 (N - 1) = "
                             f"{4 + 2 * (n - 1)} (own velocity, own position, others' relative positions)")
        if act.shape != (m, h, n, 2):
            raise InputError(f"actions: shape {act.shape}, expected {(m, h, n, 2)} to match observations")
        if gl.shape != (m, h, k, 2):
            raise InputError(f"goals: shape {gl.shape}, expected {(m, h, k, 2)} (2-D goals per step)")
        rew = None if rewards is None else _checked("rewards", rewards, 3)
        if rew is not None and rew.shape != (m, h, n):
            raise InputError(f"rewards: shape {rew.shape}, expected {(m, h, n)}")
        z = None if assignments is None else _checked("assignments", assignments, 3)
        if z is not None:
            if z.shape != (m, h, n):
                raise InputError(f"assignments: shape {z.shape}, expected {(m, h, n)}")
            if z.min() < 0 or z.max() >= k:
                raise InputError(f"assignments: goal indices must lie in [0, {k}), "
                                 f"found [{z.min()}, {z.max()}]")
        meta = dict(metadata or {})
        env = meta.get("env", {})
        for key, actual in (("n_agents", n), ("n_goals", k), ("horizon", h)):
            if key in env and env[key] != actual:
                raise InputError(f"metadata: env.{key}={env[key]} contradicts the arrays ({actual}); "
                                 "fix the metadata or the arrays")
        if "episodes" in meta and meta["episodes"] != m:
            raise InputError(f"metadata: episodes={meta['episodes']} contradicts the arrays ({m})")
        meta["episodes"] = m
        return cls(observations=obs, actions=act, goals=gl, rewards=rew,
                   hidden_assignments=z, metadata=meta)

    @property
    def n_episodes(self) -> int:
        return int(self.observations.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.observations.shape[1])

    @property
    def n_agents(self) -> int:
        return int(self.observations.shape[2])

    @property
    def n_goals(self) -> int:
        return int(self.goals.shape[2])

    def unlabeled(self) -> Demonstrations:
        """The same data without the hidden assignment: what every non-oracle learner gets."""
        return replace(self, hidden_assignments=None)

    def subset(self, episodes: int, start: int = 0) -> Demonstrations:
        """`episodes` consecutive episodes from episode `start` (by default the first ones)."""
        if not (1 <= episodes and 0 <= start and start + episodes <= self.n_episodes):
            raise InputError(f"episodes {start}..{start + episodes - 1}: the dataset has "
                             f"{self.n_episodes} (0..{self.n_episodes - 1})")
        cut = slice(start, start + episodes)
        return replace(
            self, observations=self.observations[cut], actions=self.actions[cut],
            goals=self.goals[cut],
            rewards=None if self.rewards is None else self.rewards[cut],
            hidden_assignments=None if self.hidden_assignments is None else self.hidden_assignments[cut],
            metadata={**self.metadata, "episodes": episodes})

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"observations": self.observations, "actions": self.actions, "goals": self.goals}
        if self.rewards is not None:
            out["rewards"] = self.rewards
        if self.hidden_assignments is not None:
            out["assignments"] = self.hidden_assignments
        return out

    def save(self, path: str | Path, force: bool = True) -> Path:
        """Write the dataset atomically; refuses to replace an existing file unless `force`."""
        path = Path(path)
        if path.exists() and not force:
            raise InputError(f"--out {path}: file exists; pass --force to overwrite it")
        arrays = self.arrays()
        meta = {**self.metadata, "format_version": FORMAT_VERSION, "sha256": checksum(arrays),
                "arrays": {k: {"shape": list(v.shape), "dtype": v.dtype.str} for k, v in arrays.items()},
                "evaluation_only": ["assignments"]}
        with atomic_write(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, arr, allow_pickle=False)
                zf.writestr(zipfile.ZipInfo(f"{name}.npy", ZIP_DATE), buf.getvalue(),
                            compress_type=zipfile.ZIP_DEFLATED)
            zf.writestr(zipfile.ZipInfo("metadata.json", ZIP_DATE),
                        json.dumps(meta, indent=2, sort_keys=True), compress_type=zipfile.ZIP_DEFLATED)
        return path

    @classmethod
    def load(cls, path: str | Path, field: str = "--data") -> Demonstrations:
        """Read and verify a dataset file (checksum, shapes, dtypes, metadata).

        `field` names the option the path came from, for the error message.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{field} {path}: no such file; create one with `lga generate --out {path}`")
        try:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                if "metadata.json" not in names:
                    raise InputError(f"{path}: metadata.json missing; not an lga dataset")
                meta = json.loads(zf.read("metadata.json"))
                arrays = {}
                for name in ARRAY_DTYPES:
                    if f"{name}.npy" in names:
                        with zf.open(f"{name}.npy") as f:
                            arrays[name] = np.lib.format.read_array(
                                io.BytesIO(f.read()), allow_pickle=False)
        except (zipfile.BadZipFile, EOFError, OSError, json.JSONDecodeError, ValueError) as e:
            if isinstance(e, InputError):
                raise
            raise InputError(f"{path}: unreadable or truncated dataset ({type(e).__name__}: {e}); "
                             "regenerate it with `lga generate`") from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise InputError(f"{path}: format_version {meta.get('format_version')!r}, this lga reads "
                             f"{FORMAT_VERSION}")
        for name in REQUIRED:
            if name not in arrays:
                raise InputError(f"{path}: array {name!r} missing; see docs/dataset-format.md")
        if checksum(arrays) != meta.get("sha256"):
            raise InputError(f"{path}: checksum mismatch, the arrays were altered or corrupted; "
                             "regenerate the file")
        meta = {k: v for k, v in meta.items() if k not in ("sha256", "arrays", "format_version",
                                                           "evaluation_only")}
        return cls.from_arrays(arrays["observations"], arrays["actions"], arrays["goals"],
                               assignments=arrays.get("assignments"), rewards=arrays.get("rewards"),
                               metadata=meta)

    def summary(self) -> str:
        """A short human-readable description."""
        lines = [f"episodes M={self.n_episodes}  horizon H={self.horizon}  agents N={self.n_agents}  "
                 f"goals K={self.n_goals}  obs dim D={self.observations.shape[-1]}"]
        if self.rewards is not None:
            team = self.rewards.sum(axis=(1, 2))
            lines.append(f"team episodic reward: mean {team.mean():.3f}  std {team.std():.3f}")
        lines.append("assignments: " + ("present (evaluation only)" if self.hidden_assignments
                                        is not None else "absent"))
        act = np.abs(self.actions)
        lines.append(f"action |u|: mean {act.mean():.3f}  max {act.max():.3f}")
        for key in ("seed", "noise", "expert"):
            if key in self.metadata:
                lines.append(f"{key}: {self.metadata[key]}")
        return "\n".join(lines)
