"""The build step that records the commit a wheel is built from (lga/_commit.txt, read by
`lga --version`); everything else is in pyproject.toml.
"""

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


def _commit() -> str:
    def git(*args: str) -> str:
        try:
            out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                                 cwd=Path(__file__).parent)
        except (OSError, subprocess.SubprocessError):
            return ""
        return out.stdout.strip() if out.returncode == 0 else ""

    commit = git("rev-parse", "HEAD")
    if commit and git("status", "--porcelain", "--untracked-files=no"):
        commit += "-dirty"
    return commit


class BuildWithCommit(build_py):
    """build_py, then lga/_commit.txt in the built package (nothing when git cannot say)."""

    def run(self) -> None:
        super().run()
        commit = _commit()
        if commit and not self.editable_mode:
            target = Path(self.build_lib) / "lga" / "_commit.txt"
            target.write_text(commit + "\n")


setup(cmdclass={"build_py": BuildWithCommit})
