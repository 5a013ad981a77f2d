"""lga's progress bar: tqdm without its monitor thread.

lga forks processes (the grid's workers). tqdm's monitor thread takes tqdm's lock every few
seconds, and a fork at that moment copies the lock into the child held by a thread the child
does not have: the child's first bar, even a disabled one, then waits on it forever.
"""

from __future__ import annotations

from tqdm import tqdm


class ProgressBar(tqdm):
    """tqdm that never starts the monitor thread (which only retunes bars that update unevenly)."""

    monitor_interval = 0
