"""Builders of hostile dataset and checkpoint files for the fault tests: zips written entry by
entry (any bytes, any declared size), .npy headers that lie, and genuine zip bombs made in
milliseconds (a deflate stream of repeated, flushed blocks of zeros; its CRC computed with
zlib's crc32_combine algorithm instead of over gigabytes)."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from lga.data.format import ZIP_DATE, checksum

# ------------------------------------------------------------------------------------ CRC-32 math


def _gf2_times(mat: list[int], vec: int) -> int:
    out, i = 0, 0
    while vec:
        if vec & 1:
            out ^= mat[i]
        vec >>= 1
        i += 1
    return out


def _gf2_square(mat: list[int]) -> list[int]:
    return [_gf2_times(mat, mat[n]) for n in range(32)]


def crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """CRC-32 of A + B from crc32(A), crc32(B) and len(B) (zlib's crc32_combine)."""
    if len2 <= 0:
        return crc1
    op = [0xEDB88320] + [1 << (n - 1) for n in range(1, 32)]  # the operator for one zero bit
    op = _gf2_square(_gf2_square(op))  # four zero bits
    while len2:  # zlib's loop, with its two unrolled halves as one: op runs over 1, 2, 4, ... zero bytes
        op = _gf2_square(op)
        if len2 & 1:
            crc1 = _gf2_times(op, crc1)
        len2 >>= 1
    return crc1 ^ crc2


def crc32_of_zeros(n: int) -> int:
    """crc32(bytes(n)) by doubling, O(log n)."""
    crc, length, block_crc, block_len = 0, 0, zlib.crc32(b"\0"), 1
    while n:
        if n & 1:
            crc = crc32_combine(crc, block_crc, block_len) if length else block_crc
            length += block_len
        block_crc = crc32_combine(block_crc, block_crc, block_len)
        block_len *= 2
        n >>= 1
    return crc


# ------------------------------------------------------------------------------------ raw zip files


def raw_zip(entries: list[tuple[str, bytes, int, int, int]], flags: int = 0) -> bytes:
    """A zip of (name, stored bytes, method, declared uncompressed size, crc) entries, exactly as
    given: nothing is checked or recomputed."""
    out, directory = io.BytesIO(), []
    for name, data, method, size, crc in entries:
        offset = out.tell()
        raw_name = name.encode()
        out.write(struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, flags, method, 0, 33, crc, len(data), size,
                              len(raw_name), 0))
        out.write(raw_name)
        out.write(data)
        directory.append(struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, flags, method, 0, 33, crc,
                                     len(data), size, len(raw_name), 0, 0, 0, 0, 0, offset) + raw_name)
    start = out.tell()
    for d in directory:
        out.write(d)
    out.write(struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(directory), len(directory),
                          out.tell() - start, start, 0))
    return out.getvalue()


def deflate_zeros(head: bytes, zeros: int) -> tuple[bytes, int]:
    """A raw deflate stream of `head` followed by `zeros` zero bytes, and its CRC-32, in about a
    thousandth of the size and without ever holding the zeros (flushed 1 MiB blocks repeat)."""
    block = 1 << 20
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    start = c.compress(head) + c.flush(zlib.Z_FULL_FLUSH)
    unit = c.compress(bytes(block)) + c.flush(zlib.Z_FULL_FLUSH)
    assert unit == c.compress(bytes(block)) + c.flush(zlib.Z_FULL_FLUSH)  # a reset state each time
    whole, rest = divmod(zeros, block)
    tail = c.compress(bytes(rest)) + c.flush()
    crc = crc32_combine(zlib.crc32(head), crc32_of_zeros(zeros), zeros)
    return start + unit * whole + tail, crc


def npy_header(shape: tuple[int, ...], descr: str = "<f4", fortran: bool = False,
               version: tuple[int, int] = (1, 0), raw: str | None = None) -> bytes:
    """The bytes of a .npy header (any shape, even one no memory could hold)."""
    text = raw if raw is not None else \
        f"{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape!r}, }}"
    buf = io.BytesIO()
    buf.write(b"\x93NUMPY" + bytes(version))
    body = text.encode("latin1")
    pad = 64 - (len(body) + 1 + (10 if version == (1, 0) else 12)) % 64
    body += b" " * pad + b"\n"
    buf.write(struct.pack("<H" if version == (1, 0) else "<I", len(body)))
    buf.write(body)
    return buf.getvalue()


def npy(arr: np.ndarray) -> bytes:
    """An .npy entry as an attacker would write it: an object array becomes a header of dtype
    object and a pickle, as numpy writes one, which the loader must refuse unread."""
    if arr.dtype.hasobject:
        return npy_header(arr.shape, "|O") + pickle.dumps(arr, protocol=3)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr)
    return buf.getvalue()


def metadata_for(arrays: dict[str, np.ndarray], **extra: Any) -> dict[str, Any]:
    """Metadata that passes the checksum for `arrays` as given (so the array checks are reached)."""
    some = next(iter(arrays.values()))
    episodes = int(some.shape[0]) if some.ndim else 1
    return {"format_version": 1, "sha256": checksum(arrays), "episodes": episodes, **extra}


def dataset_zip(path: Path, entries: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> Path:
    """A zip with these entries (bytes as given) written by zipfile."""
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in entries.items():
            zf.writestr(zipfile.ZipInfo(name, ZIP_DATE), data, compress_type=method)
    return path


def dataset_with(path: Path, arrays: dict[str, np.ndarray], meta: Any = None, **extra: Any) -> Path:
    """A dataset file holding exactly these arrays (no validation) with a matching checksum."""
    entries = {f"{k}.npy": npy(v) for k, v in arrays.items()}
    meta = metadata_for(arrays, **extra) if meta is None else meta
    entries["metadata.json"] = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    return dataset_zip(path, entries)


def entries_of(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def snapshot(*roots: Path) -> dict[str, str]:
    """Every file (by SHA-256) and folder under `roots`: what a failing command must not change."""
    out: dict[str, str] = {}
    for root in roots:
        for p in sorted(root.rglob("*")):
            if p.is_symlink() or not (p.is_file() or p.is_dir()):
                out[str(p)] = "special"
            elif p.is_dir():
                out[str(p)] = "folder"
            elif p.stat().st_size > 64 * 1024**2:  # a huge (sparse) fixture: its identity will do
                st = p.stat()
                out[str(p)] = f"{st.st_size}:{st.st_mtime_ns}:{st.st_ino}"
            else:
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out
