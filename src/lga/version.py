"""Which lga this is: the version and the commit it was built from (`lga --version`, the records
of `lga reproduce`).

A wheel carries its commit in `lga/_commit.txt`, written by setup.py's build step from the
checkout it was built in; an editable install (or a checkout on sys.path) asks git, so the
answer is the code that runs now, with "-dirty" when tracked files differ from the commit.
"""

from __future__ import annotations

import subprocess
from importlib import resources
from pathlib import Path

from lga import __version__

COMMIT_FILE = "_commit.txt"


def git_commit(package: Path | None = None) -> str:
    """The commit of the lga checkout this code runs from ('-dirty' with local changes), or
    'unknown' when lga is installed outside its own repository (`package`: the lga folder).

    Args:
        package: the lga package folder; None: this module's folder.

    Returns:
        The 40-hex commit, with "-dirty" when tracked files changed; "unknown" without git, in
        another repository, or when git fails or takes over 5 s.
    """
    package = (package or Path(__file__).parent).resolve()

    def git(*args: str) -> str:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=5, cwd=package)
        return out.stdout.strip() if out.returncode == 0 else ""

    try:
        top = git("rev-parse", "--show-toplevel")
        if not top or (Path(top) / "src" / "lga").resolve() != package:
            return "unknown"  # some other repository (or none) holds this installed copy
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return (commit + ("-dirty" if dirty else "")) if commit else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def build_commit() -> str:
    """The commit this lga was built from: the wheel's record, else the checkout's (git_commit).

    Returns:
        A 40-hex commit (maybe "-dirty"), or "unknown".
    """
    try:
        baked = (resources.files("lga") / COMMIT_FILE).read_text().strip()
    except (OSError, UnicodeDecodeError):
        baked = ""
    return baked or git_commit()


def version_line() -> str:
    """What `lga --version` prints.

    Returns:
        "lga VERSION (commit COMMIT)".
    """
    return f"lga {__version__} (commit {build_commit()})"
