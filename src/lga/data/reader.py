"""The bounded reader of dataset files: a ZIP of `.npy` entries whose sizes are checked from the
zip directory and the `.npy` headers, against the file's size and the limits below, before any
array is allocated (docs/dataset-format.md, limits), so a hostile file costs milliseconds.
"""

from __future__ import annotations

import io
import math
import struct
import zipfile
from typing import IO, Any

import numpy as np

from lga.data.validation import check_metadata
from lga.errors import InputError
from lga.schema import parse_json

# The arrays a file may hold, by entry name. Float arrays are cast to float32 and then checked
# finite; observations may instead be uint8 (images) and actions int64 (discrete indices).
ARRAY_NAMES = ("observations", "actions", "goals", "positions", "features", "rewards", "assignments",
               "terminations", "truncations", "lengths", "present")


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


def gib(n: int) -> str:
    """A byte count for a message: MiB, GiB or TiB.

    Args:
        n: bytes.

    Returns:
        Three significant digits and the largest unit of TiB / GiB it reaches, else MiB ("0.5 MiB").
    """
    for unit, size in (("TiB", 1024**4), ("GiB", 1024**3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1024**2:.3g} MiB"


def check_zip_directory(fp: IO[bytes], size: int, where: str, fix: str = FIX_FILE,
                        max_entries: int = MAX_ENTRIES) -> None:
    """Read a zip's end record ourselves: refuse a directory too large to parse in memory.

    Args:
        fp: the open archive (binary, seekable); left at offset 0.
        size: the file's size in bytes.
        where: the file's name in the message.
        fix: what the user should do, appended to the message.
        max_entries: the most entries the directory may list.

    Raises:
        InputError: no end record (not a zip, or truncated), a damaged zip64 record, more than
            max_entries entries or a directory over MAX_DIRECTORY_BYTES.
    """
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
    limits, and all together not out of proportion to the file's size (a zip bomb).
    """
    wanted = {"metadata.json", *(f"{n}.npy" for n in ARRAY_NAMES)}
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
    an array of exactly that size (never more than the header promised and the entry holds).
    """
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


def read_archive(fp: IO[bytes], where: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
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
            for name in ARRAY_NAMES:
                if f"{name}.npy" in entries:
                    with zf.open(entries[f"{name}.npy"]) as f:
                        arrays[name] = _read_npy(f, entries[f"{name}.npy"], where)
    except InputError:
        raise
    except Exception as e:  # zipfile, zlib and numpy raise many types for a damaged file
        raise InputError(f"{where}: unreadable or truncated dataset ({type(e).__name__}: "
                         f"{' '.join(str(e).split())[:100]}); {FIX_FILE}") from None
    return meta, arrays
