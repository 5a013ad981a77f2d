"""The on-disk format of a dataset (docs/dataset-format.md): a ZIP of one `.npy` entry per array
and `metadata.json`, fixed entry times (the same data gives the same bytes), no pickle, and a
SHA-256 of the arrays checked on every load.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from lga.data.reader import read_archive
from lga.errors import InputError
from lga.io import atomic_write

FORMAT_VERSION = 2  # what `save` writes; format-1 files are read, never written


READABLE_VERSIONS = (1, 2)


V1_ARRAYS = ("observations", "actions", "goals", "rewards", "assignments")


REQUIRED = ("observations", "actions", "goals")


EVALUATION_ONLY = ("assignments",)


ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed entry time: the same data gives the same bytes


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, in name order.

    Args:
        arrays: {entry name: array}, as `Demonstrations.arrays()` gives them.

    Returns:
        The hex digest (64 characters); the same arrays give the same digest on any machine.
    """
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

# metadata.json keys the file format owns (the rest is the dataset's own metadata)
FILE_KEYS = ("sha256", "arrays", "format_version", "evaluation_only", "n_actions")


def write_file(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write the arrays and metadata atomically, with their checksum and layout in the metadata."""
    meta = {**meta, "sha256": checksum(arrays), "evaluation_only": list(EVALUATION_ONLY),
            "arrays": {k: {"shape": list(v.shape), "dtype": v.dtype.str} for k, v in arrays.items()}}
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, arr, allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", ZIP_DATE), buf.getvalue(),
                        compress_type=zipfile.ZIP_DEFLATED)
        zf.writestr(zipfile.ZipInfo("metadata.json", ZIP_DATE),
                    json.dumps(meta, indent=2, sort_keys=True), compress_type=zipfile.ZIP_DEFLATED)


def read_file(path: str | Path, field: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The metadata and arrays of a dataset file, its size limits, version, required arrays and
    checksum verified (the arrays' own checks are Demonstrations.from_arrays'); a refusal names
    `field` and the file.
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
        meta, arrays = read_archive(fp, where)
    version = meta.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise InputError(f"{where}: format_version {version!r}, this lga reads "
                         f"{' and '.join(map(str, READABLE_VERSIONS))}; regenerate the file with this lga")
    if version == 1:  # entries format 1 did not know are never read, as before
        arrays = {k: v for k, v in arrays.items() if k in V1_ARRAYS}
    for name in REQUIRED:
        if name not in arrays:
            raise InputError(f"{where}: array {name!r} missing; see docs/dataset-format.md")
    if checksum(arrays) != meta.get("sha256"):
        raise InputError(f"{where}: checksum mismatch, the arrays were altered or corrupted; "
                         "regenerate the file")
    return meta, arrays
