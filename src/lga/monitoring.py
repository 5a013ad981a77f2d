"""Watching training live: TensorBoard event files beside metrics.csv (the optional extra
`lga[tensorboard]`; `lga train --tensorboard`, `lga.train(..., tensorboard=True)`).

Every numeric column of a run's metrics.csv becomes a scalar `train/<column>` at step
`iteration` (log evidence, objective, switch rate, the accuracy where the data has labels,
seconds, ...), written as training writes the row, into RUN/tensorboard; `tensorboard --logdir
RUN/tensorboard` shows it while the run goes on. Non-finite values (bc's log evidence, the
first EM steps' share of changed goals) are left out. Each `lga train` session writes its own
event file, starting with TensorBoard's purge marker at the first step it writes, so a resumed
run shows each step once.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from lga.errors import InputError
from lga.runs import TENSORBOARD

TAG_PREFIX = "train/"
TENSORBOARD_FIX = "install the extra: pip install 'lga[tensorboard]'"


def check_tensorboard(field: str = "--tensorboard") -> None:
    """Refuse TensorBoard logging where the `tensorboard` package is missing.

    Args:
        field: the option named in the message.

    Raises:
        InputError: tensorboard is not installed.
    """
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        raise InputError(f"{field}: TensorBoard is not installed; {TENSORBOARD_FIX}")


def tensorboard_folder(run: str | Path) -> Path:
    """RUN/tensorboard, refused when it is a link (lga never writes through a link in a run folder).

    Args:
        run: the run folder.

    Returns:
        The folder's path (it need not exist yet).

    Raises:
        InputError: it is a symbolic link or not a folder.
    """
    folder = Path(run) / TENSORBOARD
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise InputError(f"{folder}: is a link or not a folder; lga writes TensorBoard files only into a "
                         "folder of its own: remove it")
    return folder


class TensorBoardLog:
    """A `lga.trainer.train` log: the scalars of each new metrics row into RUN/tensorboard.

    Called with every row so far after each write of metrics.csv; the first call writes all of
    them (a resumed run's restored rows too, after the purge marker at their first step), later
    calls the rows added since.
    """

    def __init__(self, run: str | Path) -> None:
        check_tensorboard()
        self.folder = tensorboard_folder(run)
        self.writer: Any = None
        self.written = 0  # rows of this session's calls already written

    def __call__(self, rows: list[dict[str, float]]) -> None:
        if not rows:
            return
        if self.writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self.folder.mkdir(parents=True, exist_ok=True)
            self.writer = SummaryWriter(str(self.folder), purge_step=int(rows[0]["iteration"]))
        for row in rows[self.written:]:
            step = int(row["iteration"])
            for key, value in row.items():
                if key != "iteration" and isinstance(value, int | float) and math.isfinite(value):
                    self.writer.add_scalar(TAG_PREFIX + key, float(value), step)
        self.written = len(rows)
        self.writer.flush()

    def close(self) -> None:
        """Flush and close the event file (a later call opens a new one)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def read_scalars(folder: str | Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars of a run's TensorBoard folder as TensorBoard reads them (its own reader,
    purge markers applied): {column: [(step, value), ...]} by step.

    Args:
        folder: RUN/tensorboard.

    Returns:
        One list per `train/` tag, the prefix removed.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag.removeprefix(TAG_PREFIX): [(e.step, e.value) for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"] if tag.startswith(TAG_PREFIX)}
