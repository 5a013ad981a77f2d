"""The demonstration dataset: `Demonstrations`, its format (docs/dataset-format.md), its
checksum, saving and loading.

A dataset holds M episodes of horizon H with N agents and K goals. Format 2 takes any
observation shape, continuous or discrete actions, goals of any dimension, optional agent
positions, terminations / truncations and episodes of different lengths; format-1 files (lga's
own observation layout, no final observation) still load and train exactly as before. The
sub-goal assignment that generated a dataset, if known, is kept in `hidden_assignments`: it is
for evaluation only, and every learner receives `unlabeled()` data, a copy without it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from lga.data.format import FILE_KEYS, FORMAT_VERSION, read_file, write_file
from lga.data.validation import (
    MAX_ACTIONS,
    check_actions,
    check_array,
    check_ends,
    check_env,
    check_flags,
    check_floats,
    check_indices,
    check_metadata,
    check_observations,
    check_shape,
    default_ends,
    zero_padding,
)
from lga.errors import InputError

# What a format-1 dataset lacks, for the note `lga inspect`, `train` and `export` print.
V1_LACKS = ("the final observation", "terminations and truncations", "agent positions (read from "
            "observations[..., 2:4], lga's layout)", "episode lengths")


@dataclass(frozen=True)
class Demonstrations:
    """Expert demonstrations; shapes with M episodes, H steps, N agents, K goals, G goal dimensions.

    Format 2 (`version == 2`) holds the final observation: `observations` has H + 1 steps.
    A format-1 dataset (`version == 1`) has H observation steps of lga's own layout and none of
    the format-2 arrays; `lacks()` says what that means.
    """

    observations: np.ndarray  # [M, H+1, N, *obs_shape] float32 or uint8 (format 1: [M, H, N, D])
    actions: np.ndarray  # [M, H, N, A] float32, or discrete [M, H, N] int64 in [0, n_actions)
    goals: np.ndarray  # [M, H or H+1, K, G] float32, G^t per step
    rewards: np.ndarray | None = None  # [M, H, N] float32
    hidden_assignments: np.ndarray | None = field(default=None, repr=False)  # [M, H, N] z^t, eval only
    metadata: dict[str, Any] = field(default_factory=dict)
    positions: np.ndarray | None = None  # [M, H+1, N, G] float32: the relative-goal input's origin
    features: np.ndarray | None = None  # [M, H+1, N, F] float32 beside the observation (e.g. velocity)
    terminations: np.ndarray | None = None  # [M, H, N] bool (format 2)
    truncations: np.ndarray | None = None  # [M, H, N] bool (format 2)
    lengths: np.ndarray | None = None  # [M] int64: steps of each episode; the rest is padding
    present: np.ndarray | None = None  # [M, H, N] bool: agent i was observed at step t (None: always)
    n_actions: int | None = None  # discrete actions: the size of the action space
    version: int = FORMAT_VERSION

    @classmethod
    def from_arrays(cls, observations: Any, actions: Any, goals: Any,
                    assignments: Any = None, rewards: Any = None,
                    metadata: dict[str, Any] | None = None, *, positions: Any = None,
                    features: Any = None, terminations: Any = None, truncations: Any = None,
                    lengths: Any = None, n_actions: int | None = None,
                    present: Any = None) -> Demonstrations:
        """Validate plain arrays (docs/dataset-format.md) and wrap them.

        Args:
            observations: [M, H+1, N, *obs_shape] floats or uint8 images, the final observation
                included (H steps of lga's own layout is a format-1 dataset).
            actions: continuous [M, H, N, A] floats, or discrete [M, H, N] integers.
            goals: the goal set G^t, [M, H, K, G] or [M, H+1, K, G].
            assignments: optional z^t [M, H, N] goal indices; evaluation only.
            rewards: optional [M, H, N].
            metadata: optional JSON-able dict (env, source, ...).
            positions: optional [M, H+1, N, G]; when given the decoder sees the goal relative
                to them, otherwise the absolute goal.
            features: optional [M, H+1, N, F] vector beside the observation (e.g. velocity).
            terminations: optional [M, H, N] bools: the agent's episode ended there (none
                by default).
            truncations: optional [M, H, N] bools: cut off there; by default every agent not
                terminated is truncated at its episode's last step.
            lengths: optional [M] steps of each episode, for episodes of different lengths
                (steps from `lengths[m]` on are padding, masked out of training).
            n_actions: the number of discrete actions (required with discrete actions).
            present: optional [M, H, N] bools: False where agent i was not observed at step t
                (its observation and action there are placeholders: no evidence, no training).

        Returns:
            The validated dataset; a bad array is an InputError naming it.
        """
        act = check_actions(actions)
        m, h, n = act.shape[:3]
        if m < 1 or h < 1:
            raise InputError(f"actions: need at least one episode and one step, got shape {act.shape}")
        if n < 2:
            raise InputError(f"observations: N={n} agents; a multi-agent dataset needs N >= 2")
        obs = check_observations(observations)
        gl = check_floats("goals", check_array("goals", goals, 4))
        k = gl.shape[2]
        if k < 1:
            raise InputError(f"goals: K={k}; need at least one goal per step")
        extras = {"positions": positions, "features": features, "terminations": terminations,
                  "truncations": truncations, "lengths": lengths, "n_actions": n_actions,
                  "present": present}
        if obs.shape[:3] == (m, h, n):  # H observations: the format-1 layout
            given = [name for name, v in extras.items() if v is not None]
            if given:
                raise InputError(f"observations: {h} steps like the actions, the format-1 layout; "
                                 f"{', '.join(given)} need format 2: give H+1 = {h + 1} observation "
                                 "steps (the final observation included)")
            return cls._format1(obs, act, gl, assignments, rewards, metadata)
        if obs.shape[:3] != (m, h + 1, n):
            raise InputError(f"observations: shape {obs.shape}, expected [M, H+1, N, ...] = "
                             f"[{m}, {h + 1}, {n}, ...] to match actions {act.shape} (the final "
                             "observation included)")
        g = gl.shape[3]
        if gl.shape[:2] not in ((m, h), (m, h + 1)) or g < 1:
            raise InputError(f"goals: shape {gl.shape}, expected [{m}, {h} or {h + 1}, K, G] with G >= 1")
        pos = None if positions is None else check_floats("positions", check_array("positions", positions, 4))
        check_shape("positions", pos, (m, h + 1, n, g), "[M, H+1, N, G], in the goals' coordinates")
        feat = None if features is None else check_floats("features", check_array("features", features, 4))
        if feat is not None and feat.shape[:3] != (m, h + 1, n):
            raise InputError(f"features: shape {feat.shape}, expected [{m}, {h + 1}, {n}, F]")
        length = None if lengths is None else check_indices("lengths", check_array("lengths", lengths, 1),
                                                       "integer step counts")
        check_shape("lengths", length, (m,), "one length per episode")
        if length is not None and (length.min() < 1 or length.max() > h):
            raise InputError(f"lengths: each episode's length must lie in [1, H={h}], found "
                             f"[{length.min()}, {length.max()}]")
        term = None if terminations is None else \
            check_flags("terminations", check_array("terminations", terminations))
        check_shape("terminations", term, (m, h, n), "[M, H, N]")
        trunc = None if truncations is None else \
            check_flags("truncations", check_array("truncations", truncations))
        check_shape("truncations", trunc, (m, h, n), "[M, H, N]")
        seen = None if present is None else check_flags("present", check_array("present", present))
        check_shape("present", seen, (m, h, n), "[M, H, N], one flag per step and agent")
        term = np.zeros((m, h, n), dtype=bool) if term is None else term
        trunc = default_ends(m, h, n, length, term) if trunc is None else trunc
        check_ends(term, trunc, length)
        if act.ndim == 3:
            if isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer):
                raise InputError("n_actions: discrete actions need the size of the action space "
                                 "(n_actions=, e.g. 5 for mpe2's discrete actions)")
            if not 1 <= n_actions <= MAX_ACTIONS:
                raise InputError(f"n_actions={n_actions}: must lie in [1, {MAX_ACTIONS}]")
            if act.min() < 0 or act.max() >= n_actions:
                raise InputError(f"actions: discrete action indices must lie in [0, {n_actions}), "
                                 f"found [{act.min()}, {act.max()}]")
            n_actions = int(n_actions)
        elif n_actions is not None:
            raise InputError("n_actions: given for continuous actions; it is for discrete [M, H, N] "
                             "action indices only")
        rew, z, meta = cls._common(m, h, n, k, assignments, rewards, metadata)
        if length is not None:  # padding holds zeros, so equal data has equal checksums
            obs, gl, act = (zero_padding(a, length, a.shape[1] - h) for a in (obs, gl, act))
            pos, feat, rew, z, seen = (None if a is None else zero_padding(a, length, a.shape[1] - h)
                                       for a in (pos, feat, rew, z, seen))
        return cls(observations=obs, actions=act, goals=gl, rewards=rew, hidden_assignments=z,
                   metadata=meta, positions=pos, features=feat, terminations=term,
                   truncations=trunc, lengths=length, n_actions=n_actions, present=seen, version=2)

    @classmethod
    def _format1(cls, obs: np.ndarray, act: np.ndarray, gl: np.ndarray, assignments: Any,
                 rewards: Any, metadata: dict[str, Any] | None) -> Demonstrations:
        """A format-1 dataset: lga's observation layout, 2-D forces and 2-D goals, H steps."""
        m, h, n = act.shape[:3]
        k = gl.shape[2]
        if obs.ndim != 4 or obs.dtype != np.float32 or obs.shape[3] != 4 + 2 * (n - 1):
            raise InputError(f"observations: shape {obs.shape}: H={h} steps (no final observation) is "
                             f"format 1, lga's own layout of last dimension 4 + 2 (N - 1) = "
                             f"{4 + 2 * (n - 1)} (own velocity, own position, others' relative "
                             f"positions); for any other observation give H+1 = {h + 1} steps")
        if act.shape != (m, h, n, 2):
            raise InputError(f"actions: shape {act.shape}, expected {(m, h, n, 2)} (format 1: 2-D forces)")
        if gl.shape != (m, h, k, 2):
            raise InputError(f"goals: shape {gl.shape}, expected {(m, h, k, 2)} (format 1: 2-D goals "
                             "per step)")
        rew, z, meta = cls._common(m, h, n, k, assignments, rewards, metadata)
        return cls(observations=obs, actions=act, goals=gl, rewards=rew, hidden_assignments=z,
                   metadata=meta, version=1)

    @staticmethod
    def _common(m: int, h: int, n: int, k: int, assignments: Any, rewards: Any,
                metadata: dict[str, Any] | None) -> tuple[np.ndarray | None, np.ndarray | None,
                                                          dict[str, Any]]:
        """Rewards, hidden assignments and metadata, checked against (M, H, N, K)."""
        rew = None if rewards is None else check_floats("rewards", check_array("rewards", rewards, 3))
        check_shape("rewards", rew, (m, h, n), "[M, H, N]")
        z = None if assignments is None else \
            check_indices("assignments", check_array("assignments", assignments, 3))
        if z is not None:
            check_shape("assignments", z, (m, h, n), "[M, H, N]")
            if z.min() < 0 or z.max() >= k:
                raise InputError(f"assignments: goal indices must lie in [0, {k}), "
                                 f"found [{z.min()}, {z.max()}]")
        meta = check_metadata(dict(metadata or {}))
        meta.pop("n_actions", None)  # a field of the dataset, not of its metadata
        env = meta.get("env", {})
        for key, actual in (("n_agents", n), ("n_goals", k), ("horizon", h)):
            if key in env and env[key] != actual:
                raise InputError(f"metadata: env.{key}={env[key]} contradicts the arrays ({actual}); "
                                 "fix the metadata or the arrays")
        if "episodes" in meta and meta["episodes"] != m:
            raise InputError(f"metadata: episodes={meta['episodes']} contradicts the arrays ({m})")
        check_env(meta)
        meta["episodes"] = m
        return rew, z, meta

    # ------------------------------------------------------------------------------ shape

    @property
    def n_episodes(self) -> int:
        """M: the number of episodes."""
        return int(self.actions.shape[0])

    @property
    def horizon(self) -> int:
        """H: the most steps of an episode (`lengths` gives each one's own)."""
        return int(self.actions.shape[1])

    @property
    def n_agents(self) -> int:
        """N: the number of agents."""
        return int(self.actions.shape[2])

    @property
    def n_goals(self) -> int:
        """K: the number of candidate goals per step."""
        return int(self.goals.shape[2])

    @property
    def goal_dim(self) -> int:
        """G: the dimension of a goal (2 for lga's landmarks)."""
        return int(self.goals.shape[3])

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """One agent's observation shape: (D,) for vectors, (C, H, W) for images."""
        return tuple(int(d) for d in self.observations.shape[3:])

    @property
    def discrete(self) -> bool:
        """Whether actions are indices into n_actions discrete actions."""
        return self.actions.ndim == 3

    # ------------------------------------------------------------------ what a learner reads

    def step_observations(self) -> np.ndarray:
        """The observation each action was taken on  [M, H, N, *obs_shape].

        Returns:
            A view without the final observation (format 2); format 1's observations as they are.
        """
        return self.observations[:, :self.horizon]

    def step_goals(self) -> np.ndarray:
        """G^t at each step an action was taken  [M, H, K, G].

        Returns:
            A view of `goals` without a final step, if it has one.
        """
        return self.goals[:, :self.horizon]

    def step_features(self) -> np.ndarray | None:
        """The vector beside the observation at each step  [M, H, N, F], if any.

        Returns:
            A view of `features` without the final step; None when the dataset has none.
        """
        return None if self.features is None else self.features[:, :self.horizon]

    def step_positions(self) -> np.ndarray | None:
        """Each agent's position at each step  [M, H, N, G], the origin of its relative goal:
        the `positions` array, lga's own layout's observations[..., 2:4] in format 1, or None
        (the decoder then sees the absolute goal).

        Returns:
            [M, H, N, G] view, or None for a format-2 dataset without positions.
        """
        if self.version == 1:
            return self.observations[..., 2:4]
        return None if self.positions is None else self.positions[:, :self.horizon]

    def step_mask(self) -> np.ndarray | None:
        """Which steps are real (not padding)  [M, H] bool, or None when every episode has H.

        Returns:
            [M, H] bool, True for t < lengths[m]; None without `lengths`.
        """
        if self.lengths is None:
            return None
        return np.arange(self.horizon)[None, :] < self.lengths[:, None]

    def agent_mask(self) -> np.ndarray | None:
        """Which (step, agent) pairs carry evidence  [M, H, N] bool: real steps where the agent
        was observed; None when every agent is observed at every step.

        Returns:
            `present` and `step_mask()` combined, or None when the dataset has neither.
        """
        steps = self.step_mask()
        if self.present is None:
            return None if steps is None else np.repeat(steps[..., None], self.n_agents, axis=2)
        return self.present if steps is None else self.present & steps[..., None]

    def unlabeled(self) -> Demonstrations:
        """The same data without the hidden assignment: what every non-oracle learner gets.

        Returns:
            A copy with hidden_assignments None, sharing every other array.
        """
        return replace(self, hidden_assignments=None)

    def lacks(self) -> list[str]:
        """What this dataset's format cannot hold (empty for format 2).

        Returns:
            Phrases for messages (V1_LACKS) for format 1, [] for format 2.
        """
        return list(V1_LACKS) if self.version == 1 else []

    def note(self) -> str:
        """One line on what a format-1 dataset lacks, or '' for format 2.

        Returns:
            The note `lga inspect`, `train` and `export` print, or "".
        """
        if self.version != 1:
            return ""
        return (f"note: format-1 dataset: no {'; no '.join(self.lacks())}. It trains as before; "
                "Minari export and episodes of different lengths need format 2 (regenerate it, or "
                "save your arrays with H+1 observations)")

    def subset(self, episodes: int, start: int = 0) -> Demonstrations:
        """`episodes` consecutive episodes from episode `start` (by default the first ones).

        Args:
            episodes: how many episodes, at least 1.
            start: the index of the first.

        Returns:
            A dataset of those episodes (every per-episode array sliced, metadata["episodes"]
            updated).

        Raises:
            InputError: the range does not lie within the dataset.
        """
        if not (1 <= episodes and 0 <= start and start + episodes <= self.n_episodes):
            raise InputError(f"episodes {start}..{start + episodes - 1}: the dataset has "
                             f"{self.n_episodes} (0..{self.n_episodes - 1})")
        cut = slice(start, start + episodes)
        per_episode = {f.name: getattr(self, f.name)[cut] for f in fields(self)
                       if isinstance(getattr(self, f.name), np.ndarray)}
        return replace(self, **per_episode, metadata={**self.metadata, "episodes": episodes})

    # ----------------------------------------------------------------------------- files

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array the dataset holds, by its file entry name (hidden labels as `assignments`).

        Returns:
            {entry name: array}, the optional ones only where present; what `save` writes and
            `checksum` hashes.
        """
        out = {"observations": self.observations, "actions": self.actions, "goals": self.goals}
        for name, value in (("positions", self.positions), ("features", self.features),
                            ("rewards", self.rewards), ("assignments", self.hidden_assignments),
                            ("terminations", self.terminations), ("truncations", self.truncations),
                            ("lengths", self.lengths), ("present", self.present)):
            if value is not None:
                out[name] = value
        return out

    def save(self, path: str | Path, force: bool = True) -> Path:
        """Write the dataset atomically; refuses to replace an existing file unless `force`.

        Args:
            path: the file to write (.npz by convention).
            force: replace an existing file.

        Returns:
            The path written.
        """
        path = Path(path)
        if path.exists() and not force:
            raise InputError(f"--out {path}: file exists; pass --force to overwrite it")
        if self.version == 1:
            raise InputError(f"--out {path}: this is a format-1 dataset (written by an older lga), "
                             "which lga reads but no longer writes; train on its file as it is, or "
                             "regenerate the data")
        arrays = self.arrays()
        meta = {**self.metadata, "format_version": self.version}
        if self.n_actions is not None:
            meta["n_actions"] = self.n_actions
        write_file(path, arrays, meta)
        return path

    @classmethod
    def load(cls, path: str | Path, field: str = "--data") -> Demonstrations:
        """Read and verify a dataset file (limits, checksum, shapes, dtypes, metadata).

        Sizes are checked from the zip directory and the .npy headers, against the file's size
        and the limits above, before anything is allocated.

        Args:
            path: the dataset file.
            field: the option the path came from, for the error message.

        Returns:
            The dataset (format 1 or 2, as written).
        """
        meta, arrays = read_file(path, field)
        version = meta["format_version"]
        where = f"{field} {path}"
        n_actions = meta.get("n_actions") if version == 2 else None
        meta = {k: v for k, v in meta.items() if k not in FILE_KEYS}
        extra: dict[str, Any] = {} if version == 1 else {
            "positions": arrays.get("positions"), "features": arrays.get("features"),
            "terminations": arrays.get("terminations"), "truncations": arrays.get("truncations"),
            "lengths": arrays.get("lengths"), "n_actions": n_actions, "present": arrays.get("present")}
        try:
            demos = cls.from_arrays(arrays["observations"], arrays["actions"], arrays["goals"],
                                    assignments=arrays.get("assignments"), rewards=arrays.get("rewards"),
                                    metadata=meta, **extra)
            if demos.version != version:
                raise InputError(f"observations: shape {arrays['observations'].shape} is the format-"
                                 f"{demos.version} layout but the file says format {version}")
        except InputError as e:
            raise InputError(f"{where}: {e}") from None
        return demos

    def summary(self) -> str:
        """A short human-readable description (what `lga inspect DATA` prints).

        Returns:
            Several lines: sizes, format, observation and action kinds, lengths, rewards, whether
            labels are present, action statistics, known metadata, and the format-1 note.
        """
        kind = (f"discrete actions ({self.n_actions})" if self.discrete
                else f"continuous actions A={self.actions.shape[3]}")
        lines = [f"episodes M={self.n_episodes}  horizon H={self.horizon}  agents N={self.n_agents}  "
                 f"goals K={self.n_goals}  goal dim G={self.goal_dim}",
                 f"format {self.version}  observations {list(self.obs_shape)} {self.observations.dtype}"
                 + (f"  features F={self.features.shape[3]}" if self.features is not None else "")
                 + f"  {kind}  positions " + ("present" if self.step_positions() is not None else
                                              "absent (absolute goal input)")]
        if self.lengths is not None:
            lines.append(f"episode lengths: {self.lengths.min()}..{self.lengths.max()} "
                         f"(mean {self.lengths.mean():.1f})")
        if self.present is not None:
            lines.append(f"agents observed: {self.present.mean():.1%} of (step, agent) pairs (the rest "
                         "masked: no evidence, no training)")
        if self.rewards is not None:
            team = self.rewards.sum(axis=(1, 2))
            lines.append(f"team episodic reward: mean {team.mean():.3f}  std {team.std():.3f}")
        lines.append("assignments: " + ("present (evaluation only)" if self.hidden_assignments
                                        is not None else "absent"))
        if self.discrete:
            counts = np.bincount(self.actions.ravel(), minlength=self.n_actions or 1)
            lines.append("action counts: " + " ".join(str(int(c)) for c in counts[:16]))
        else:
            act = np.abs(self.actions)
            lines.append(f"action |u|: mean {act.mean():.3f}  max {act.max():.3f}")
        for key in ("seed", "noise", "expert", "source"):
            if key in self.metadata:
                lines.append(f"{key}: {self.metadata[key]}")
        if self.note():
            lines.append(self.note())
        return "\n".join(lines)
