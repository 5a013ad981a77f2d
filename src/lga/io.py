"""Atomic file writes: a temporary file in the target's folder, renamed into place, and the
sweep that removes the temporary files a killed process left behind.

A temporary file is named `.<name>.lga-<pid>-<random>.tmp` (the name cut so the whole stays
within the file system's limit), so a later run can tell our own leftovers from anything else
and from the files a live process is still writing: only files of that pattern whose writing
process is gone are removed.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from lga.errors import InputError

NAME_MAX = 255  # bytes per file name on the usual file systems (os.pathconf says for a folder)
_TEMP = re.compile(r"^\.(?P<stem>.*)\.lga-(?P<pid>\d{1,10})-[0-9a-f]{8}\.tmp$", re.DOTALL)
_SUFFIX_BYTES = len(".lga-4294967295-01234567.tmp") + 1  # the pattern's bytes beyond the stem


def name_max(folder: Path) -> int:
    """The longest file name (in bytes) the file system under `folder` takes.

    Args:
        folder: an existing folder on the file system in question.

    Returns:
        The limit in bytes; NAME_MAX (255) where the OS cannot say (no such folder, no pathconf).
    """
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return NAME_MAX


def _stem(name: str, limit: int) -> str:
    """`name` cut to leave room for the temporary pattern, on a character boundary."""
    room = max(limit - _SUFFIX_BYTES, 1)
    return os.fsencode(name)[:room].decode("utf-8", "ignore") or "_"


def temp_name(path: Path) -> str:
    """A fresh temporary file name for `path`, `.<name>.lga-<pid>-<random>.tmp`, its stem cut
    so the whole fits the file system of the folder (so sweep_temp can tell whose it is).

    Args:
        path: the final file; its folder's file system sets the length limit.

    Returns:
        The bare file name (no folder), unique per call through 8 random hex digits.
    """
    return f".{_stem(path.name, name_max(path.parent))}.lga-{os.getpid()}-{secrets.token_hex(4)}.tmp"


def final_name(path: str | Path) -> Path | None:
    """The file a temporary file of ours stands for (its stem may be cut), or None.

    Args:
        path: any path.

    Returns:
        FOLDER/<name> for FOLDER/.<name>.lga-<pid>-<random>.tmp; None for other names.
    """
    path = Path(path)
    m = _TEMP.match(path.name)
    return None if m is None else path.parent / m["stem"]


def check_target(path: str | Path, field: str = "--out") -> None:
    """Refuse, before any work, a path the file system cannot hold: a name over its length
    limit, a part of the path that is a file, or a folder this process may not write in (a
    temporary file of ours is made there and removed). What the OS tells only at the write
    (a full disk) is its error then, after which nothing under a final name has changed.

    Args:
        path: the file or folder about to be written (it need not exist yet).
        field: the option the error message names ("--out").

    Raises:
        InputError: a part of the path is longer than the file system takes, or the nearest
            existing ancestor is a file.
    """
    path = Path(path)

    def check_names(limit: int) -> None:
        for part in path.parts:
            if len(os.fsencode(part)) > limit:
                raise InputError(f"{field} {str(path)[:40]}...: a name in it is {len(os.fsencode(part))} "
                                 f"bytes; this file system takes at most {limit}; use a shorter name")

    check_names(NAME_MAX)  # before any stat, which would fail on it
    ancestor = path.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"{field} {path}: {ancestor} is a file, not a folder; fix the path")
    check_names(name_max(ancestor))
    folder = path if path.is_dir() else ancestor  # where the files (or the folder) will be made
    probe = folder / temp_name(folder / "probe")
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600))
    except OSError as e:
        raise InputError(f"{field} {path}: cannot write in {folder} ({e.strerror or e}); choose a "
                         "location you may write to") from None
    os.unlink(probe)


def pid_alive(pid: int) -> bool:
    """Whether a process with this id is running (one we may not signal counts as running; a
    zombie, ended but not yet reaped by its parent, does not).

    Args:
        pid: a process id; 0 and negative ids are nobody's (os.kill would signal a group).

    Returns:
        True for a live process, False for none, a zombie or an id no process can have.
    """
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return pid < 2**31  # someone else's live process; an impossible id is nobody's
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc (not Linux): it exists
    return state not in ("Z", "X")


def sweep_temp(folder: str | Path, target: str | None = None) -> list[Path]:
    """Remove our temporary files in `folder` whose writing process is gone; returns them.

    With `target`, only those of that final file name. Files of other patterns, and those
    of a live process (which may still rename them into place), are left alone.

    Args:
        folder: the folder to sweep (not recursive); a missing one, or a file, has nothing.
        target: a final file name ("model.pt"): sweep only its temporary files; None: all.

    Returns:
        The paths removed.
    """
    folder = Path(folder)
    stem = None if target is None else _stem(target, name_max(folder))
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for entry in entries:
        m = _TEMP.match(entry.name)
        if m is None or (stem is not None and m["stem"] != stem) or pid_alive(int(m["pid"])):
            continue
        if entry.is_file(follow_symlinks=False):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def temp_files(root: str | Path) -> list[Path]:
    """Every file of our temporary pattern under `root` (any process's), for checks and tests.

    Args:
        root: the folder searched, recursively.

    Returns:
        The matching paths, sorted.
    """
    return sorted(p for p in Path(root).rglob(".*.tmp") if _TEMP.match(p.name))


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; rename it over `path` only on success.

    An interrupted or failing write leaves any existing file at `path` untouched and no
    half-written file under the final name; leftovers of killed writers of the same file are
    swept first. The file gets the usual permissions (0666 less the umask).

    Args:
        path: the final file; its folder is created if missing.
        mode: os.fdopen's mode, "wb" for bytes or "w" for text.

    Yields:
        The open temporary file; it is flushed, fsynced and renamed to `path` when the
        with-block ends without an exception, and removed when it raises.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_temp(path.parent, path.name)
    tmp = path.parent / temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT), and SIGTERM where lga's CLI handles it, until the block is done,
    then let the first one act (KeyboardInterrupt, or the CLI's Terminated).

    For torch.save: an exception raised inside the write callback of its C++ zip writer comes
    out as a RuntimeError ("unexpected pos ..."), which would read as a bug in lga rather than
    an interruption. Outside the main thread, or for a signal without a Python handler (ignored,
    or SIGTERM's default, which ends the process at once), nothing changes.

    Yields:
        Nothing; the block runs with those signals recorded instead of acted on.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handlers: dict[int, Callable[[int, Any], Any]] = {
        int(sig): h for sig in (signal.SIGINT, signal.SIGTERM) if callable(h := signal.getsignal(sig))}
    caught: list[int] = []
    for sig in handlers:
        signal.signal(sig, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if caught:
        handlers[caught[0]](caught[0], None)  # default_int_handler raises KeyboardInterrupt
