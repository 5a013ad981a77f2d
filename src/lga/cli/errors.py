"""The error boundary's words: one line per failure, naming the option a path came from and the
fix, and what an interruption leaves.
"""

from __future__ import annotations

import argparse
import errno
from pathlib import Path

_OS_FIX = {
    errno.ENOSPC: "the disk is full; free space or write elsewhere",
    errno.EDQUOT: "the disk quota is used up; free space or write elsewhere",
    errno.EFBIG: "the file is larger than this file system or the process's limit (ulimit -f) takes; "
                 "write elsewhere",
    errno.EACCES: "permission denied; choose a location you may use",
    errno.EPERM: "not permitted; choose a location you may use",
    errno.EROFS: "the file system is read-only; write elsewhere",
    errno.ENAMETOOLONG: "a name in the path is too long (most file systems take 255 bytes); shorten it",
    errno.ENOTDIR: "a part of the path is a file, not a folder; fix the path",
    errno.EISDIR: "is a folder; give a file name",
    errno.ENOENT: "no such file or folder; check the path",
    errno.EEXIST: "already exists; choose another name",
    errno.ELOOP: "too many symbolic links; fix the path",
    errno.EIO: "input/output error; check the disk",
}


_INTERRUPTED = {
    "train": "the last checkpoint is kept; continue with the same command and --resume",
    "reproduce": "finished cells are kept; run the same command again to continue",
    "demo": "finished cells are kept; run the same command again to continue",
    "generate": "nothing was written; run it again",
    "record": "nothing was written; run it again",
    "import": "nothing was written; run it again",
    "infer": "nothing was written; run it again",
    "render": "nothing was written; run it again",
    "plot": "figures already written are complete; run it again for the rest",
}


def _field_of(args: argparse.Namespace, filename: str | None) -> str:
    """The option (or argument) whose path holds `filename`, for an OS error's message."""
    if not filename:
        return ""
    target = Path(filename).absolute()
    for dest, label in (("out", "--out"), ("data", "--data"), ("run", "RUN"), ("file", "FILE"),
                        ("results", "RESULTS")):
        value = getattr(args, dest, None)
        if value:
            given_path = Path(value).absolute()
            if target == given_path or given_path in target.parents or target in given_path.parents:
                return label + " "
    return ""


def os_error_message(e: OSError, args: argparse.Namespace) -> str:
    """The one-line message of an OSError: the option the path came from, the OS's words and,
    for known errnos, the fix.

    Args:
        e: the error.
        args: the parsed options (to name the option a path belongs to, and the verb).

    Returns:
        The message, for `train` with a note that finished files are intact.
    """
    from lga.io import final_name

    fix = _OS_FIX.get(e.errno or 0, "")
    what = e.strerror or type(e).__name__
    name = e.filename if isinstance(e.filename, str) else None
    if name is not None and final_name(name) is not None:  # our hidden temporary file: name the target
        name = str(final_name(name))
    text = f"{_field_of(args, name)}{name}: {what}" if name else what
    if fix and fix.split(";")[0] not in what.lower():
        text += f"; {fix}"
    if args.command == "train":
        text += "; no finished file was damaged (continue with --resume once fixed)"
    return text


def _one_line(text: str) -> str:
    return " ".join(text.split())
