"""Demonstration datasets: validation, the on-disk format (docs/dataset-format.md), loading.

A dataset holds M episodes of horizon H with N agents and K goals. The sub-goal assignment
that generated it, if known, is kept in `hidden_assignments`: it is for evaluation only, and
every learner receives `unlabeled()` data, a copy without it.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import struct
import zipfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import IO, Any

import numpy as np

from lga.config import EnvConfig, ExpertConfig
from lga.errors import InputError
from lga.io import atomic_write
from lga.schema import of_dataclass, parse_json, validate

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

# Limits of what `load` reads (docs/dataset-format.md), all checked from the zip directory and
# the .npy headers before any array is allocated.
MAX_DATA_BYTES = 2 * 1024**3  # all arrays together, uncompressed
MAX_FILE_BYTES = MAX_DATA_BYTES + 64 * 1024**2  # the file itself
MAX_RATIO = 100  # uncompressed / file size, beyond FREE_BYTES: a real dataset is about 2:1
FREE_BYTES = 64 * 1024**2  # a file may expand to this much whatever its ratio
MAX_METADATA_BYTES = 1024**2
MAX_ENTRIES = 64
MAX_DIRECTORY_BYTES = 1024**2  # the zip's central directory
READ_CHUNK = 16 * 1024**2  # arrays are read into place in chunks of this many bytes
FIX_FILE = "regenerate it with `lga generate`, or save your arrays with Demonstrations.save"

METADATA_SCHEMA: dict[str, Any] = {
    "format_version": int, "sha256": str, "episodes": int, "seed": int, "noise": float,
    "arrays": {"*": {"shape": [int], "dtype": str}}, "evaluation_only": [str],
    "env": of_dataclass(EnvConfig), "expert": {**of_dataclass(ExpertConfig), "name": str},
    "versions": {"*": str},
}


def check_metadata(meta: Any, where: str = "metadata") -> dict[str, Any]:
    """Metadata of known fields with the right types, and an env that is a valid environment."""
    fix = "fix the metadata (docs/dataset-format.md) or regenerate the dataset"
    validate(meta, METADATA_SCHEMA, where, fix)
    if "episodes" in meta and meta["episodes"] < 1:
        raise InputError(f"{where}: episodes={meta['episodes']} must be at least 1; {fix}")
    return meta


def check_env(meta: dict[str, Any]) -> None:
    """The metadata's env, where given, must be an environment lga can build (for evaluation)."""
    env = meta.get("env")
    if env:
        names = {f.name for f in fields(EnvConfig)}
        try:
            EnvConfig(**{k: v for k, v in env.items() if k in names})
        except (TypeError, ValueError) as e:
            raise InputError(f"metadata: env is not a valid environment ({e}); fix the metadata "
                             "or regenerate the dataset") from None


def _checked(name: str, value: Any, ndim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim:
        raise InputError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}; "
                         "see docs/dataset-format.md for the layout")
    want = ARRAY_DTYPES[name]
    if want is np.int64:
        if not np.issubdtype(arr.dtype, np.integer):
            raise InputError(f"{name}: expected integer goal indices, got dtype {arr.dtype}")
        return np.ascontiguousarray(arr.astype(want, copy=False))
    if not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"{name}: expected floating-point values, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr.astype(want, copy=False))
    if not np.all(np.isfinite(out)):  # after the cast: 1e300 in float64 is inf in float32
        raise InputError(f"{name}: contains NaN or infinite values (or values beyond float32's "
                         f"range, {np.finfo(np.float32).max:.2e}); drop or repair those steps")
    return out


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        try:  # the bytes of a.tobytes(), without the copy
            raw: Any = a.reshape(-1).view(np.uint8)
        except (TypeError, ValueError):  # object arrays (hostile input): copy
            raw = a.tobytes()
        h.update(raw)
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
        if k < n:
            raise InputError(f"goals: K={k} goals for N={n} agents; each agent needs its own goal "
                             "(one-goal-per-agent assignment), so give K >= N goals per step")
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
        meta = check_metadata(dict(metadata or {}))
        env = meta.get("env", {})
        for key, actual in (("n_agents", n), ("n_goals", k), ("horizon", h)):
            if key in env and env[key] != actual:
                raise InputError(f"metadata: env.{key}={env[key]} contradicts the arrays ({actual}); "
                                 "fix the metadata or the arrays")
        if "episodes" in meta and meta["episodes"] != m:
            raise InputError(f"metadata: episodes={meta['episodes']} contradicts the arrays ({m})")
        check_env(meta)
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
        """Read and verify a dataset file (limits, checksum, shapes, dtypes, metadata).

        Sizes are checked from the zip directory and the .npy headers, against the file's size
        and the limits above, before anything is allocated. `field` names the option the path
        came from, for the error message.
        """
        path = Path(path)
        if not path.exists():
            raise InputError(f"{field} {path}: no such file; create one with `lga generate --out {path}`")
        if path.is_dir():
            raise InputError(f"{field} {path}: is a folder; give the dataset file (.npz)")
        if not path.is_file():
            raise InputError(f"{field} {path}: not a regular file; give the dataset file (.npz)")
        where = f"{field} {path}"
        with open(path, "rb") as fp:
            meta, arrays = _read_archive(fp, where)
        if meta.get("format_version") != FORMAT_VERSION:
            raise InputError(f"{where}: format_version {meta.get('format_version')!r}, this lga reads "
                             f"{FORMAT_VERSION}; regenerate the file with this lga")
        for name in REQUIRED:
            if name not in arrays:
                raise InputError(f"{where}: array {name!r} missing; see docs/dataset-format.md")
        if checksum(arrays) != meta.get("sha256"):
            raise InputError(f"{where}: checksum mismatch, the arrays were altered or corrupted; "
                             "regenerate the file")
        meta = {k: v for k, v in meta.items() if k not in ("sha256", "arrays", "format_version",
                                                           "evaluation_only")}
        try:
            return cls.from_arrays(arrays["observations"], arrays["actions"], arrays["goals"],
                                   assignments=arrays.get("assignments"), rewards=arrays.get("rewards"),
                                   metadata=meta)
        except InputError as e:
            raise InputError(f"{where}: {e}") from None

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


# ------------------------------------------------------------------------------ bounded reading


def gib(n: int) -> str:
    """A byte count for a message: MiB, GiB or TiB."""
    for unit, size in (("TiB", 1024**4), ("GiB", 1024**3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1024**2:.3g} MiB"


def check_zip_directory(fp: IO[bytes], size: int, where: str, fix: str = FIX_FILE,
                        max_entries: int = MAX_ENTRIES) -> None:
    """Read a zip's end record ourselves: refuse a directory too large to parse in memory."""
    tail_len = min(size, 22 + 65535)
    fp.seek(size - tail_len)
    tail = fp.read(tail_len)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise InputError(f"{where}: unreadable or truncated (not a zip archive); {fix}")
    _, _, _, _, entries, cd_size, _, _ = struct.unpack("<4s4H2LH", tail[at:at + 22])
    if (entries == 0xFFFF or cd_size == 0xFFFFFFFF) and at >= 20 and tail[at - 20:at - 16] == b"PK\x06\x07":
        (offset,) = struct.unpack("<Q", tail[at - 12:at - 4])  # the zip64 end record
        if offset + 56 > size:
            raise InputError(f"{where}: damaged zip64 directory; {fix}")
        fp.seek(offset)
        record = fp.read(56)
        if record[:4] != b"PK\x06\x06":
            raise InputError(f"{where}: damaged zip64 directory; {fix}")
        entries, cd_size = struct.unpack("<QQ", record[32:48])
    if entries > max_entries or cd_size > MAX_DIRECTORY_BYTES:
        raise InputError(f"{where}: the archive lists {entries} entries ({gib(cd_size)} of directory), "
                         f"more than the {max_entries} allowed; {fix}")
    fp.seek(0)


def _entries(zf: zipfile.ZipFile, size: int, where: str) -> dict[str, zipfile.ZipInfo]:
    """The entries lga reads, each checked: plain deflate or stored, not encrypted, within the
    limits, and all together not out of proportion to the file's size (a zip bomb)."""
    wanted = {"metadata.json", *(f"{n}.npy" for n in ARRAY_DTYPES)}
    found: dict[str, zipfile.ZipInfo] = {}
    for info in zf.infolist():
        if info.filename not in wanted:
            continue  # entries lga does not know are never read
        if info.filename in found:
            raise InputError(f"{where}: {info.filename} appears twice in the archive; {FIX_FILE}")
        if info.flag_bits & 0x1:
            raise InputError(f"{where}: {info.filename} is encrypted; {FIX_FILE}")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise InputError(f"{where}: {info.filename} uses compression method {info.compress_type}; "
                             f"lga reads stored or deflated entries; {FIX_FILE}")
        found[info.filename] = info
    total = sum(i.file_size for n, i in found.items() if n != "metadata.json")
    if total > MAX_DATA_BYTES:
        raise InputError(f"{where}: the arrays would take {gib(total)}, over the {gib(MAX_DATA_BYTES)} "
                         "a dataset may hold; split the demonstrations into several files")
    if total > max(FREE_BYTES, MAX_RATIO * size):
        raise InputError(f"{where}: {gib(size)} of file claims {gib(total)} of arrays, "
                         f"{total / max(size, 1):.0f}x; more than {MAX_RATIO}x is refused as a zip bomb; "
                         f"{FIX_FILE}")
    meta = found.get("metadata.json")
    if meta is not None and meta.file_size > MAX_METADATA_BYTES:
        raise InputError(f"{where}: metadata.json is {gib(meta.file_size)}, over the "
                         f"{gib(MAX_METADATA_BYTES)} allowed; {FIX_FILE}")
    return found


def _read_npy(f: IO[bytes], info: zipfile.ZipInfo, where: str) -> np.ndarray:
    """One .npy entry: its header checked against the entry's size, then read in chunks into
    an array of exactly that size (never more than the header promised and the entry holds)."""
    name = f"{where}: {info.filename}"
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise InputError(f"{name}: .npy format version {version} is not read; {FIX_FILE}")
    if dtype.hasobject or dtype.kind not in "fiub" or dtype.itemsize > 16 or dtype.fields is not None:
        raise InputError(f"{name}: dtype {dtype} is not a plain number type (object arrays would need "
                         f"pickle, which lga never runs); {FIX_FILE}")
    if any(not isinstance(d, int) or d < 0 for d in shape):
        raise InputError(f"{name}: invalid shape {shape}; {FIX_FILE}")
    nbytes = math.prod(shape) * dtype.itemsize
    header = f.tell()
    if header + nbytes != info.file_size:
        raise InputError(f"{name}: the header declares shape {shape} ({gib(nbytes)}) but the entry "
                         f"holds {info.file_size - header} bytes of data; {FIX_FILE}")
    arr = np.empty(shape[::-1] if fortran else shape, dtype=dtype)
    buf = arr.reshape(-1).view(np.uint8).data
    at = 0
    while at < nbytes:
        got = f.readinto(buf[at:at + READ_CHUNK])  # type: ignore[attr-defined]
        if not got:
            raise InputError(f"{name}: ends after {at} of {nbytes} bytes (truncated); {FIX_FILE}")
        at += got
    if f.read(1):  # also makes zipfile check the entry's CRC
        raise InputError(f"{name}: longer than its header says; {FIX_FILE}")
    return arr.T if fortran else arr


def _read_archive(fp: IO[bytes], where: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """metadata.json (validated) and the arrays of a dataset file; any damage is an InputError."""
    size = fp.seek(0, io.SEEK_END)
    if size > MAX_FILE_BYTES:
        raise InputError(f"{where}: {gib(size)} is over the {gib(MAX_FILE_BYTES)} a dataset may "
                         "take; split the demonstrations into several files")
    check_zip_directory(fp, size, where)
    try:
        with zipfile.ZipFile(fp) as zf:
            entries = _entries(zf, size, where)
            if "metadata.json" not in entries:
                raise InputError(f"{where}: metadata.json missing; not an lga dataset")
            with zf.open(entries["metadata.json"]) as f:
                text = f.read(MAX_METADATA_BYTES + 1)
            meta = parse_json(text, f"{where}: metadata.json", FIX_FILE)
            if not isinstance(meta, dict):
                raise InputError(f"{where}: metadata.json holds {type(meta).__name__}, not an object; "
                                 f"{FIX_FILE}")
            check_metadata(meta, f"{where}: metadata")
            arrays = {}
            for name in ARRAY_DTYPES:
                if f"{name}.npy" in entries:
                    with zf.open(entries[f"{name}.npy"]) as f:
                        arrays[name] = _read_npy(f, entries[f"{name}.npy"], where)
    except InputError:
        raise
    except Exception as e:  # zipfile, zlib and numpy raise many types for a damaged file
        raise InputError(f"{where}: unreadable or truncated dataset ({type(e).__name__}: "
                         f"{' '.join(str(e).split())[:100]}); {FIX_FILE}") from None
    return meta, arrays
