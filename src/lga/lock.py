"""Folder locks: one owner writes a folder (a run, a grid cell) at a time, and readers never
see it mid-write.

A lock is `fcntl.flock` on FOLDER/.lock, held for as long as the owner works there. The kernel
releases it when the process ends, however it ends (kill -9 included), so no lock is ever
stale; the owner writes its PID and what it does into the file for the message another
process gets ("R is in use by PID 123 (lga train)"). Readers take the lock shared, for the
moment they read. Locks are re-entrant within a process (the CLI takes a run's lock, then the
trainer takes it again).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
import time
from collections.abc import Iterator
from pathlib import Path

from lga.errors import InputError
from lga.io import pid_alive

LOCK = ".lock"
_held: dict[str, tuple[int, int, bool]] = {}  # folder -> (fd, depth, exclusive), this process


class InUse(InputError):
    """Another process owns the folder."""


def _key(folder: Path) -> str:
    return str(folder.resolve())


def _open_lock(folder: Path, flags: int) -> int:
    """Open FOLDER/.lock without following a symbolic link there: a link planted in a run folder
    must not make lga truncate or write the file it points to.
    """
    path = folder / LOCK
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as e:
        if path.is_symlink():
            raise InputError(f"{path}: is a symbolic link; lga never follows links in a folder it "
                             "writes: remove it") from None
        raise e
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:  # a FIFO, a device, a hard link elsewhere
        os.close(fd)
        raise InputError(f"{path}: is not a plain file of lga's own (a hard link, a device or a pipe); "
                         "remove it")
    return fd


def owner(folder: str | Path) -> tuple[int | None, str]:
    """(PID, what it does) recorded in FOLDER/.lock by its last exclusive owner, if any.

    Args:
        folder: the locked folder.

    Returns:
        (pid, what): pid None when there is no readable lock file or it records no PID (a
        clean end truncates it); what "" when nothing is recorded.
    """
    try:
        fd = _open_lock(Path(folder), os.O_RDONLY)
    except (OSError, InputError):
        return None, ""
    try:
        text = os.read(fd, 400).decode(errors="replace")
    except OSError:
        return None, ""
    finally:
        os.close(fd)
    pid, _, what = text.strip().partition(" ")
    return (int(pid) if pid.isdigit() else None), what.strip()


def in_use_message(folder: Path) -> str:
    """The message of an InUse error: the owner's PID and work where a live other process
    recorded them, else that a reader holds the folder for a moment.

    Args:
        folder: the folder whose lock could not be taken.

    Returns:
        One line ending in what to do.
    """
    pid, what = owner(folder)
    if pid is not None and pid != os.getpid() and pid_alive(pid):
        return f"{folder} is in use by PID {pid}" + (f" ({what})" if what else "") + \
            "; wait for it to finish or stop that process"
    return f"{folder} is in use by another process (reading it); try again in a moment"


def is_locked(folder: str | Path) -> bool:
    """Whether another process holds the folder's lock (exclusively); creates nothing.

    Args:
        folder: the folder to probe (a shared, non-blocking flock on its lock file).

    Returns:
        True when another process owns it exclusively; False when this process holds it, it
        has no lock file or the file cannot be opened, or only readers hold it.
    """
    folder = Path(folder)
    if folder.exists() and _key(folder) in _held:
        return False  # this process owns it
    try:
        fd = _open_lock(folder, os.O_RDONLY)
    except (OSError, InputError):
        return False  # no lock file: nobody has ever owned it, or it cannot be opened
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's shared lock
    return False


@contextlib.contextmanager
def hold(folder: str | Path, what: str, shared: bool = False, wait: bool = False) -> Iterator[None]:
    """Own `folder` (exclusively, or `shared` for a reader) for the body of the with-block.

    Not `wait`: another owner is an `InUse` error naming its PID. `wait`: block until it is
    done (a process that dies releases the lock). An exclusive hold creates the folder and its
    lock file; a shared one on a folder without a lock file holds nothing (nobody writes it).

    Args:
        folder: the folder to own.
        what: what the owner does ("lga train"), written with its PID into the lock file for
            the message another process gets (exclusive holds only).
        shared: take a reader's lock, which many processes may hold while no writer does.
        wait: block until the lock is free instead of raising.

    Raises:
        InUse: another process owns the folder (not `wait`; a reader holding it shared is
            waited for up to 2 s first).
        RuntimeError: an exclusive hold inside this process's own shared hold (a bug).
    """
    folder = Path(folder)
    if folder.exists() and (key := _key(folder)) in _held:
        fd, depth, exclusive = _held[key]
        if not shared and not exclusive:
            raise RuntimeError(f"{folder}: cannot upgrade a shared lock")  # a bug, not input
        _held[key] = (fd, depth + 1, exclusive)
        try:
            yield
        finally:
            fd, depth, exclusive = _held[key]
            _held[key] = (fd, depth - 1, exclusive)
        return
    if shared:
        try:
            fd = _open_lock(folder, os.O_RDONLY)
        except FileNotFoundError:
            yield
            return
    else:
        folder.mkdir(parents=True, exist_ok=True)
        fd = _open_lock(folder, os.O_RDWR | os.O_CREAT)
    try:
        _acquire(fd, folder, shared, wait)
        if not shared:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {what}\n".encode(), 0)
        key = _key(folder)
        _held[key] = (fd, 1, not shared)
        try:
            yield
        finally:
            del _held[key]
            if not shared:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)  # a clean end leaves no owner behind
    finally:
        os.close(fd)  # releases the lock


def _forget_in_child() -> None:
    """A forked child does not own its parent's folders: close its copies of the lock files
    (the parent's locks stay: a flock lives until every copy of its file is closed).
    """
    for fd, _, _ in _held.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _held.clear()


os.register_at_fork(after_in_child=_forget_in_child)


def _acquire(fd: int, folder: Path, shared: bool, wait: bool) -> None:
    kind = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    deadline = time.monotonic() + 2.0  # a reader holds the lock for milliseconds: wait it out
    while True:
        try:
            fcntl.flock(fd, kind | (0 if wait else fcntl.LOCK_NB))
            return
        except BlockingIOError:
            pid, _ = owner(folder)
            reader = pid is None or not pid_alive(pid)
            if not (reader and time.monotonic() < deadline):
                raise InUse(in_use_message(folder)) from None
            time.sleep(0.02)
