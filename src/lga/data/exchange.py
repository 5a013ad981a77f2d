"""Export and import: Minari datasets (the optional `minari` extra) and flat per-agent trajectories.

Minari has no multi-agent type, so an exported dataset's observation and action spaces are the
joint `Dict` of the N agents (`agent_0`, ..., each agent's own space; with `features`, each
agent's observation is a `Dict` of `observation` and `features`), rewards and terminations are
the team's (the sum of the agents' rewards; an episode terminates if any agent did), and what
lga needs beyond that travels per step in the episode's `infos` (H + 1 rows, one per
observation): `goals` [K, G], `positions` [N, G], and the per-agent `agent_rewards`,
`agent_terminations`, `agent_truncations` (row t + 1 holds step t's) and `assignments` z^t
(row t; evaluation only, as everywhere in lga). The dataset's metadata carries lga's own
(`lga_metadata`, JSON) so an import gives back the identical Demonstrations (same checksum).

The flat export writes one trajectory per (episode, agent), the fields of `imitation`'s
`Trajectory` (`obs` with the final observation, `acts`, `terminal`), for single-agent tools.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.io import atomic_write

MINARI_FIX = "install the extra: pip install 'lga[minari]'"
LGA_KEY = "lga_metadata"  # the Minari dataset metadata entry holding lga's (JSON)


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise InputError(f"Minari is not installed; {MINARI_FIX}") from None
    return minari


@contextlib.contextmanager
def minari_root(root: str | Path | None) -> Iterator[None]:
    """Minari reads its datasets folder from MINARI_DATASETS_PATH: set it for the block.

    Args:
        root: the datasets folder (made absolute); None leaves the environment as it is. The
            old value (or its absence) is restored when the block ends.
    """
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).absolute())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


DATASET_ID = re.compile(r"(?:[A-Za-z0-9_-]+/)*[A-Za-z0-9_-]+-v[0-9]+")


def check_dataset_id(dataset_id: str, field: str = "--dataset-id") -> None:
    """Refuse, before Minari creates anything, an id that is not `[namespace/]name-vN` made of
    letters, digits, `_` and `-`: Minari makes the id's folders under its root, so `..`, an
    absolute path or a space would put them elsewhere or leave them half made.

    Args:
        dataset_id: the id given.
        field: the option or argument named in the message.

    Raises:
        InputError: naming the id and the form it must take.
    """
    if not DATASET_ID.fullmatch(dataset_id):
        raise InputError(f"{field} {dataset_id[:80]!r}: give [namespace/]name-vN of letters, digits, "
                         "_ and -, e.g. lga/nav/expert-v0")


def agent_names(n: int) -> list[str]:
    """The agents' keys in the joint Dict spaces, as NavParallelEnv names them.

    Args:
        n: N agents.

    Returns:
        ["agent_0", ..., "agent_{N-1}"].
    """
    return [f"agent_{i}" for i in range(n)]


def _box(shape: tuple[int, ...], dtype: Any) -> spaces.Box:
    if np.dtype(dtype) == np.uint8:
        return spaces.Box(0, 255, shape, np.uint8)
    return spaces.Box(-np.inf, np.inf, shape, np.float32)


def joint_spaces(demos: Demonstrations) -> tuple[spaces.Dict, spaces.Dict]:
    """The joint observation and action spaces: a Dict of the N agents' own.

    Args:
        demos: the dataset.

    Returns:
        (observation space: per agent a Box of obs_shape (uint8 0..255 for images, else
        float32 unbounded), or a Dict of it and a features Box; action space: per agent
        Discrete(n_actions) or an unbounded float32 Box [A]).
    """
    names = agent_names(demos.n_agents)
    own: spaces.Space = _box(demos.obs_shape, demos.observations.dtype)
    if demos.features is not None:
        own = spaces.Dict({"observation": own, "features": _box((demos.features.shape[3],), np.float32)})
    act: spaces.Space = (spaces.Discrete(demos.n_actions) if demos.discrete and demos.n_actions
                         else _box((demos.actions.shape[3],), np.float32))
    return spaces.Dict({a: own for a in names}), spaces.Dict({a: act for a in names})


def _episode_buffers(demos: Demonstrations) -> list[Any]:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    names = agent_names(demos.n_agents)
    h, n = demos.horizon, demos.n_agents
    lengths = demos.lengths if demos.lengths is not None else np.full(demos.n_episodes, h)
    assert demos.terminations is not None and demos.truncations is not None
    buffers = []
    for m, length in enumerate(int(x) for x in lengths):
        steps, rows = slice(0, length), slice(0, length + 1)

        def after_reset(per_step: np.ndarray, fill: Any = 0) -> np.ndarray:
            """[L, ...] per step -> [L + 1, ...] per info row: row t + 1 is step t's."""
            first = np.full_like(per_step[:1], fill)
            return np.concatenate([first, per_step])

        obs: dict[str, Any] = {a: demos.observations[m, rows, i] for i, a in enumerate(names)}
        if demos.features is not None:
            obs = {a: {"observation": obs[a], "features": demos.features[m, rows, i]}
                   for i, a in enumerate(names)}
        goals = demos.goals[m, rows] if demos.goals.shape[1] == h + 1 else \
            np.concatenate([demos.goals[m, steps], demos.goals[m, length - 1:length]])
        infos: dict[str, np.ndarray] = {
            "goals": goals,
            "agent_terminations": after_reset(demos.terminations[m, steps], False),
            "agent_truncations": after_reset(demos.truncations[m, steps], False)}
        if demos.positions is not None:
            infos["positions"] = demos.positions[m, rows]
        rewards = np.zeros((length, n), np.float32) if demos.rewards is None else demos.rewards[m, steps]
        if demos.rewards is not None:
            infos["agent_rewards"] = after_reset(rewards)
        if demos.hidden_assignments is not None:
            z = demos.hidden_assignments[m, steps]
            infos["assignments"] = np.concatenate([z, z[-1:]])  # row t: z^t; the last row repeats
        if demos.present is not None:
            seen = demos.present[m, steps]
            infos["present"] = np.concatenate([seen, seen[-1:]])  # row t: step t; the last repeats
        buffers.append(EpisodeBuffer(
            id=m, observations=obs, actions={a: demos.actions[m, steps, i] for i, a in enumerate(names)},
            rewards=rewards.sum(-1).astype(np.float64), terminations=demos.terminations[m, steps].any(-1),
            truncations=demos.truncations[m, steps].any(-1) & ~demos.terminations[m, steps].any(-1),
            infos=infos))
    return buffers


def lga_metadata(demos: Demonstrations) -> dict[str, Any]:
    """What an import needs beyond the episodes to rebuild the identical Demonstrations.

    Args:
        demos: the dataset being exported.

    Returns:
        {"metadata", "horizon", "final_goals" (goals hold H + 1 steps), "lengths" (the dataset
        has them), "rewards" (it has them), "n_actions"}, JSON-able.
    """
    return {"metadata": demos.metadata, "horizon": demos.horizon, "final_goals":
            demos.goals.shape[1] == demos.horizon + 1, "lengths": demos.lengths is not None,
            "rewards": demos.rewards is not None, "n_actions": demos.n_actions}


def to_minari(demos: Demonstrations, dataset_id: str, root: str | Path | None = None,
              force: bool = False, description: str | None = None) -> Any:
    """Write `demos` as a Minari dataset (loadable with `minari.load_dataset(dataset_id)`).

    Args:
        demos: a format-2 dataset (format 1 has no final observation, which Minari needs).
        dataset_id: Minari's id, `[namespace/]name-vN`, e.g. "lga/nav/expert-v0".
        root: Minari's datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets).
        force: replace a dataset of that id.
        description: the dataset's description (default: a line on the layout).

    Returns:
        The `minari.MinariDataset` written.

    Raises:
        InputError: Minari missing, a format-1 dataset, an existing id without `force`, or an
            id Minari refuses.
    """
    check_dataset_id(dataset_id)
    check_minari_root(root)
    minari = _minari()
    if demos.version == 1:
        raise InputError("DATA: a format-1 dataset has no final observation or terminations, which a "
                         "Minari dataset holds; regenerate it (format 2) or save it with H+1 observations")
    obs_space, act_space = joint_spaces(demos)
    try:  # Minari's own rule too (a namespace of one letter is refused), before it makes folders
        from minari.dataset.minari_dataset import parse_dataset_id

        parse_dataset_id(dataset_id)
    except ValueError as e:
        raise InputError(f"--dataset-id {dataset_id}: Minari refuses it ({_short(e)})") from None
    except ImportError:
        pass
    with minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari asks for an author, a code link, an env spec ...
        if dataset_id in minari.list_local_datasets():
            if not force:
                raise InputError(f"--dataset-id {dataset_id}: a Minari dataset of that id exists; pass "
                                 "--force to replace it")
            minari.delete_dataset(dataset_id)
        try:
            dataset = minari.create_dataset_from_buffers(
                dataset_id, _episode_buffers(demos), observation_space=obs_space, action_space=act_space,
                algorithm_name=str(demos.metadata.get("expert", {}).get("name", "lga")), author="lga",
                description=description or "lga demonstrations: Dict spaces of the agents, goals / "
                "positions / per-agent rewards in infos (lga.data.exchange)", jpeg_encoding=False)
        except ValueError as e:
            raise InputError(f"--dataset-id {dataset_id}: Minari refused it ({e})") from None
        dataset.storage.update_metadata({LGA_KEY: json.dumps(lga_metadata(demos), sort_keys=True)})
    return dataset


def _unpad(rows: np.ndarray, steps: int) -> np.ndarray:
    """Zero-pad [L, ...] to [steps, ...]."""
    out = np.zeros((steps, *rows.shape[1:]), dtype=rows.dtype)
    out[:len(rows)] = rows
    return out


def check_minari_root(root: str | Path | None, field: str = "--minari-root") -> None:
    """Refuse a Minari datasets folder that is a file (or not a folder) before Minari sees it.

    Args:
        root: the folder given, or None (Minari's default).
        field: the option named in the message.

    Raises:
        InputError: `root` exists and is not a folder.
    """
    if root is not None and Path(root).exists() and not Path(root).is_dir():
        raise InputError(f"{field} {root}: is a file; give the folder Minari keeps its datasets in")


EXTRA_SCHEMA: dict[str, Any] = {"metadata": {"*": Any}, "horizon": int, "final_goals": bool, "lengths": bool,
                                "rewards": bool, "n_actions": (int, None)}
MAX_HORIZON = 100_000  # steps per episode an import accepts (lga's own env has at most 1 000)
EXPORT_AGAIN = "export it again with `lga export --to minari`, or fix the file"


def _lga_extra(text: Any, where: str) -> dict[str, Any]:
    """The `lga_metadata` entry (JSON text), parsed with bounded depth and checked field by field."""
    from lga.schema import parse_json, validate

    if text is None:
        return {}
    if not isinstance(text, str):
        raise InputError(f"{where}: expected JSON text, got {type(text).__name__}; {EXPORT_AGAIN}")
    extra = parse_json(text, where, EXPORT_AGAIN)
    if not isinstance(extra, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(extra).__name__}; {EXPORT_AGAIN}")
    validate(extra, EXTRA_SCHEMA, where, EXPORT_AGAIN)
    return extra


def _read_minari(dataset_id: str, root: str | Path | None) -> tuple[Any, Any, dict[str, Any], list[Any]]:
    """(observation space, action space, lga's metadata, episodes) of a Minari dataset; a missing
    or damaged one (its HDF5 file or metadata cut, edited or of another layout) is an InputError.
    """
    minari = _minari()
    where = f"DATASET {dataset_id}"
    with minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            dataset = minari.load_dataset(dataset_id)
        except FileNotFoundError as e:
            raise InputError(f"{where}: no such Minari dataset ({e}); list them with "
                             "`minari list local`") from None
        except ValueError as e:
            if "not found" in str(e).lower() or "no such" in str(e).lower():
                raise InputError(f"{where}: no such Minari dataset ({e}); list them with "
                                 "`minari list local`") from None
            raise InputError(f"{where}: Minari cannot read it ({_short(e)}); {EXPORT_AGAIN}") from None
        except (OSError, KeyError, TypeError, AssertionError, AttributeError, RecursionError) as e:
            raise InputError(f"{where}: damaged Minari dataset ({type(e).__name__}: {_short(e)}); "
                             f"{EXPORT_AGAIN}") from None
        extra = _lga_extra(dataset.storage.metadata.get(LGA_KEY), f"{where}: {LGA_KEY}")
        obs_space, act_space = dataset.observation_space, dataset.action_space
        if not isinstance(obs_space, spaces.Dict) or not isinstance(act_space, spaces.Dict):
            raise InputError(f"{where}: observation and action spaces must be the joint Dict of the agents "
                             "(as `lga export --to minari` writes)")
        if list(obs_space.spaces) != list(act_space.spaces) or not obs_space.spaces:
            raise InputError(f"{where}: the observation and action spaces must name the same agents "
                             f"(observations: {list(obs_space.spaces)[:8]}, "
                             f"actions: {list(act_space.spaces)[:8]})")
        try:
            episodes = list(dataset.iterate_episodes())
        except (OSError, KeyError, ValueError, TypeError, AssertionError, IndexError, RecursionError) as e:
            raise InputError(f"{where}: its episodes cannot be read ({type(e).__name__}: {_short(e)}); "
                             f"{EXPORT_AGAIN}") from None
    return obs_space, act_space, extra, episodes


def _short(e: BaseException) -> str:
    return " ".join(str(e).split())[:160]


def _rows(ep: Any, what: str, values: Any, rows: int, names: list[str] | None, key: str | None,
          where: str) -> list[np.ndarray]:
    """The per-agent arrays (or one info array) of an episode, each checked to hold `rows` rows."""
    parts = []
    for name in names or [None]:  # type: ignore[list-item]
        try:
            value = values if name is None else values[name] if key is None else values[name][key]
        except (KeyError, TypeError, IndexError):
            raise InputError(f"{where}: episode {ep.id} has no {what} for {name}; {EXPORT_AGAIN}") from None
        arr = np.asarray(value)
        label = what if name is None else f"{what} of {name}"
        if arr.ndim == 0 or len(arr) != rows:
            per = "observation" if rows == len(ep.rewards) + 1 else "step"
            raise InputError(f"{where}: episode {ep.id}'s {label} has {len(arr) if arr.ndim else 0} rows, "
                             f"not {rows} (one per {per}); {EXPORT_AGAIN}")
        parts.append(arr)
    shapes = {p.shape[1:] for p in parts}
    if len(shapes) > 1:
        seen = ", ".join(f"{n}: {p.shape}" for n, p in zip(names or [], parts, strict=True))
        raise InputError(f"{where}: episode {ep.id}'s {what} differ in shape between agents ({seen[:200]}); "
                         f"every agent's must have the same; {EXPORT_AGAIN}")
    return parts


def from_minari(dataset_id: str, root: str | Path | None = None) -> Demonstrations:
    """Read a Minari dataset laid out as `to_minari` writes it back into Demonstrations.

    A dataset lga exported comes back identical (arrays, checksum and metadata). Another one
    needs a joint Dict observation and action space of its agents and `infos["goals"]` per step
    (`positions`, `assignments`, `present`, `agent_rewards`, `agent_terminations`,
    `agent_truncations` where it has them), each with one row per observation. Every array is
    checked for its rows and shapes before it is used, so a damaged or hand-edited dataset is
    one InputError.

    Args:
        dataset_id: the Minari dataset's id.
        root: Minari's datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets).

    Returns:
        The format-2 Demonstrations.

    Raises:
        InputError: Minari missing, no such dataset, a damaged file, spaces that are not Dicts,
            episodes without infos["goals"], arrays of the wrong rows or shapes, or arrays
            Demonstrations.from_arrays refuses.
    """
    check_dataset_id(dataset_id, "DATASET")
    check_minari_root(root)
    where = f"DATASET {dataset_id}"
    obs_space, act_space, extra, episodes = _read_minari(dataset_id, root)
    names = list(obs_space.spaces)
    if not episodes or any("goals" not in ep.infos for ep in episodes):
        raise InputError(f"{where}: each episode needs infos['goals'] (the goal set per step)")
    lengths = np.array([len(ep.rewards) for ep in episodes])
    h = int(extra.get("horizon", lengths.max()))
    if not lengths.min() >= 1 or not lengths.max() <= h <= MAX_HORIZON:
        raise InputError(f"{where}: {LGA_KEY} horizon {h} does not hold its episodes of "
                         f"{lengths.min()}..{lengths.max()} steps (at most {MAX_HORIZON}); {EXPORT_AGAIN}")
    features = isinstance(obs_space[names[0]], spaces.Dict)
    obs_key = "observation" if features else None
    final_goals = extra.get("final_goals", True)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "feat", "act", "goals", "pos", "rew", "z",
                                                         "term", "trunc", "seen")}
    for ep, length in zip(episodes, (int(x) for x in lengths), strict=True):
        info = ep.infos
        obs = _rows(ep, "observations", ep.observations, length + 1, names, obs_key, where)
        cols["obs"].append(_unpad(np.stack(obs, axis=1), h + 1))
        if features:
            feat = _rows(ep, "features", ep.observations, length + 1, names, "features", where)
            cols["feat"].append(_unpad(np.stack(feat, axis=1), h + 1))
        cols["act"].append(_unpad(np.stack(_rows(ep, "actions", ep.actions, length, names, None, where),
                                           axis=1), h))
        goals = _rows(ep, "infos['goals']", info["goals"], length + 1, None, None, where)[0]
        cols["goals"].append(_unpad(goals if final_goals else goals[:-1], h + 1 if final_goals else h))
        for key, col, cut in (("positions", "pos", slice(None)), ("agent_rewards", "rew", slice(1, None)),
                              ("assignments", "z", slice(0, -1)), ("present", "seen", slice(0, -1)),
                              ("agent_terminations", "term", slice(1, None)),
                              ("agent_truncations", "trunc", slice(1, None))):
            if key in info:
                arr = _rows(ep, f"infos[{key!r}]", info[key], length + 1, None, None, where)[0]
                cols[col].append(_unpad(arr[cut], h + 1 if col == "pos" else h))
    for col, parts in cols.items():
        if parts and len({p.shape for p in parts}) > 1:
            raise InputError(f"{where}: the episodes' {col} differ in shape "
                             f"({sorted({p.shape for p in parts})[:3]}); {EXPORT_AGAIN}")
        if parts and len(parts) != len(episodes):
            raise InputError(f"{where}: only {len(parts)} of {len(episodes)} episodes have {col}; "
                             f"{EXPORT_AGAIN}")
    stacked = {k: np.stack(v) for k, v in cols.items() if v}
    n_actions = extra.get("n_actions")
    first_action = act_space[names[0]]
    if n_actions is None and isinstance(first_action, spaces.Discrete):
        n_actions = int(first_action.n)
    lengths_given = extra.get("lengths", bool((lengths != h).any()))
    try:
        return Demonstrations.from_arrays(
            stacked["obs"], stacked["act"], stacked["goals"], assignments=stacked.get("z"),
            rewards=stacked.get("rew") if extra.get("rewards", True) else None,
            metadata=extra.get("metadata", {"source": {"imported_from": f"minari:{dataset_id}"}}),
            positions=stacked.get("pos"), features=stacked.get("feat"), terminations=stacked.get("term"),
            truncations=stacked.get("trunc"), lengths=lengths if lengths_given else None, n_actions=n_actions,
            present=stacked.get("seen"))
    except InputError as e:
        raise InputError(f"{where}: {e}") from None


# ------------------------------------------------------------------------------- flat export


def per_agent_trajectories(demos: Demonstrations) -> list[dict[str, Any]]:
    """One trajectory per (episode, agent), in imitation's `Trajectory` fields: `obs` [L + 1, ...]
    (the final observation included), `acts` [L, ...], `infos` None, `terminal` (whether it
    ended in a terminal state rather than a cut); `goals` [L + 1, K, G] beside them ([L, K, G]
    where the dataset holds no final goal set), and `present` [L] (the agent was observed at
    step t; unseen steps hold zeros, not positions) where the dataset has it. The hidden
    assignment is never included.

    Args:
        demos: a format-2 dataset.

    Returns:
        M N dicts, episode-major (episode m, agent i at index m N + i), views of the arrays.

    Raises:
        InputError: a format-1 dataset.
    """
    if demos.version == 1:
        raise InputError("DATA: a format-1 dataset has no final observation, which a trajectory holds; "
                         "regenerate it (format 2)")
    assert demos.terminations is not None
    lengths = demos.lengths if demos.lengths is not None else np.full(demos.n_episodes, demos.horizon)
    out = []
    for m, length in enumerate(int(x) for x in lengths):
        final = demos.goals.shape[1] > demos.horizon
        goals = demos.goals[m, :length + 1] if final else demos.goals[m, :length]
        for i in range(demos.n_agents):
            out.append({"obs": demos.observations[m, :length + 1, i], "acts": demos.actions[m, :length, i],
                        "infos": None, "terminal": bool(demos.terminations[m, length - 1, i]),
                        "goals": goals})
            if demos.present is not None:
                out[-1]["present"] = demos.present[m, :length, i]
    return out


def save_flat(demos: Demonstrations, path: str | Path) -> Path:
    """`per_agent_trajectories` as one .npz: `obs` [M N, H + 1, ...], `acts` [M N, H, ...],
    `lengths` [M N], `terminal` [M N], `goals` [M N, H(+1), K, G] (and `present` [M N, H] where
    the dataset has it), zero-padded; trajectory j
    is `Trajectory(obs=obs[j, :L + 1], acts=acts[j, :L], infos=None, terminal=terminal[j])`
    with L = lengths[j].

    Args:
        demos: a format-2 dataset.
        path: the .npz to write, atomically (an existing file is replaced).

    Returns:
        The path written.

    Raises:
        InputError: a format-1 dataset.
    """
    trajectories = per_agent_trajectories(demos)
    h = demos.horizon
    arrays: dict[str, Any] = {
        "obs": np.stack([_unpad(t["obs"], h + 1) for t in trajectories]),
        "acts": np.stack([_unpad(t["acts"], h) for t in trajectories]),
        "lengths": np.array([len(t["acts"]) for t in trajectories], dtype=np.int64),
        "terminal": np.array([t["terminal"] for t in trajectories]),
        "goals": np.stack([_unpad(t["goals"], demos.goals.shape[1]) for t in trajectories])}
    if demos.present is not None:
        arrays["present"] = np.stack([_unpad(t["present"], h) for t in trajectories])
    path = Path(path)
    with atomic_write(path) as f:
        np.savez_compressed(f, **arrays)
    return path
