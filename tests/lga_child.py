"""Run the real `lga` command (lga.cli.main) in a child process forked from a warm server that
has already imported lga and torch, so the fault tests can start, kill -9 and restart commands
many times in seconds instead of paying the interpreter's start for each.

A child is a real process: it has its own PID, holds its own locks, forks its own pool, and
dies of a real SIGKILL. `kill_at` makes it SIGKILL itself at an exact point of its file writes
(the n-th atomic write: part-way through the data, before the rename, or just after it);
`pause_at` makes it sleep at one, so it stays alive mid-run for as long as a test needs.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.spawn
import os
import resource
import signal
import sys
from pathlib import Path
from typing import Any

PRELOAD = ["lga.cli.main", "lga.trainer", "lga.experiments.runner", "lga.evaluation", "lga.data.generate",
           "lga.plots.figures", "lga_child"]
_context: Any = None


def _warm_up() -> None:
    """Run what lga initialises lazily (torch's optimiser and autograd, zip and npy writers, a
    rollout) once in the server, so no child pays for it."""
    import io
    import tempfile

    import torch

    from lga.config import EnvConfig, ModelConfig, preset_config
    from lga.data.generate import generate_demonstrations
    from lga.evaluation import evaluate
    from lga.trainer import train

    torch.set_num_threads(1)
    demos = generate_demonstrations(2, seed=0)
    with tempfile.TemporaryDirectory() as folder:
        demos.save(Path(folder) / "d.npz")
    cfg = preset_config("lga", iterations=1, steps_per_iteration=2, model=ModelConfig(hidden=8))
    result = train(demos, cfg)
    buf = io.BytesIO()
    torch.save({"model": result.model.state_dict()}, buf)
    buf.seek(0)
    torch.load(buf, weights_only=True)
    evaluate(result.model, EnvConfig(), episodes=1)


if os.environ.get("LGA_CHILD_SERVER") == "1" and multiprocessing.current_process().name == "MainProcess" \
        and "pytest" not in sys.modules:
    _warm_up()  # imported by the forkserver's preload: the server itself


def context() -> Any:
    """The forkserver context, started once per test session with lga preloaded and warm."""
    global _context
    if _context is None:
        os.environ["OMP_NUM_THREADS"] = "1"
        os.environ["LGA_CHILD_SERVER"] = "1"
        here = str(Path(__file__).parent)
        sys.path.insert(0, here)
        # The server is a fresh interpreter that (in Python 3.11) ignores our sys.path: without
        # this it could not preload (and warm up) this module, and would say nothing.
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _context = ctx
    return _context


class _KillingFile:
    """A file that SIGKILLs its process after `left` more bytes are written to it."""

    def __init__(self, f: Any, left: int) -> None:
        self._f, self._left = f, left

    def write(self, data: Any) -> int:
        if len(data) >= self._left:
            self._f.write(data[:self._left])
            self._f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        self._left -= len(data)
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _KillingFile:
        return self

    def __exit__(self, *exc: Any) -> None:
        self._f.__exit__(*exc)

    def __iter__(self) -> Any:
        return iter(self._f)


def _arm(kill_at: tuple[str, int, int]) -> None:
    """SIGKILL this process at the n-th atomic write: ("partial", n, bytes) after that many
    bytes of it (or at its fsync, if shorter), ("before", n, 0) before its rename,
    ("after", n, 0) just after the rename."""
    phase, n, nbytes = kill_at
    count = {"open": 0, "replace": 0}
    real_fdopen, real_replace, real_fsync = os.fdopen, os.replace, os.fsync

    def fdopen(fd: int, *args: Any, **kwargs: Any) -> Any:
        f = real_fdopen(fd, *args, **kwargs)
        count["open"] += 1
        if phase == "partial" and count["open"] == n:
            os.fsync = lambda fd: os.kill(os.getpid(), signal.SIGKILL)  # the data was shorter
            return _KillingFile(f, nbytes)
        return f

    def replace(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
        count["replace"] += 1
        if phase == "before" and count["replace"] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        real_replace(src, dst, *args, **kwargs)
        if phase == "after" and count["replace"] == n:
            os.kill(os.getpid(), signal.SIGKILL)

    os.fdopen, os.replace, os.fsync = fdopen, replace, real_fsync  # type: ignore[assignment]


def _pause(pause_at: tuple[int, float]) -> None:
    """Sleep `seconds` before the rename of the n-th atomic write: the process stays alive, holding
    its locks, mid-run, without spending CPU (pool workers forked later inherit it)."""
    n, seconds = pause_at
    count = {"replace": 0}
    real_replace = os.replace

    def replace(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
        count["replace"] += 1
        if count["replace"] == n:
            import time

            time.sleep(seconds)
        real_replace(src, dst, *args, **kwargs)

    os.replace = replace  # type: ignore[assignment]


def _count_trainings(log: str) -> None:
    """Append the run folder of every train() the grid calls to `log` (one line each)."""
    import lga.experiments.runner as ex

    real = ex.train

    def counted(demos: Any, cfg: Any, run_dir: Any = None, **kwargs: Any) -> Any:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.write(fd, f"{os.getpid()} {Path(run_dir).name}\n".encode())
        os.close(fd)
        return real(demos, cfg, run_dir=run_dir, **kwargs)

    ex.train = counted  # type: ignore[assignment]


def _run(argv: list[str], out: str, err: str, kill_at: tuple[str, int, int] | None,
         fsize: int | None, count_log: str | None, pause_at: tuple[int, float] | None) -> None:
    # Ctrl-C as at a terminal, even when the tests run as a background job (which inherits
    # SIGINT ignored, and so would the server and every child).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for fd, path in ((1, out), (2, err)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    if fsize is not None:  # a full disk, as the kernel reports it: EFBIG past this size
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    if kill_at is not None:
        _arm(kill_at)
    if count_log is not None:
        _count_trainings(count_log)
    if pause_at is not None:
        _pause(pause_at)
    from lga.cli.main import main

    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _fork_and_watch(pid_file: str) -> None:
    """A process that forks a grandchild armed with the watchdog only (no prctl), then waits."""
    import time

    parent = os.getpid()
    child = os.fork()
    if child == 0:
        from lga.experiments.runner import die_with_parent

        die_with_parent(parent, use_prctl=False)
        time.sleep(60)
        os._exit(0)
    Path(pid_file).write_text(str(child))
    time.sleep(60)
    os._exit(0)


@contextlib.contextmanager
def _without_main() -> Any:
    """Children need nothing of the parent's __main__ (pytest's script): do not re-run it there."""
    real = multiprocessing.spawn.get_preparation_data

    def prepare(name: str) -> dict[str, Any]:
        data = real(name)
        data.pop("init_main_from_path", None)
        data.pop("init_main_from_name", None)
        return data

    multiprocessing.spawn.get_preparation_data = prepare  # type: ignore[assignment]
    try:
        yield
    finally:
        multiprocessing.spawn.get_preparation_data = real  # type: ignore[assignment]


def start(argv: list[str], folder: Path, name: str = "cmd", kill_at: tuple[str, int, int] | None = None,
          fsize: int | None = None, count_log: Path | None = None,
          pause_at: tuple[int, float] | None = None) -> Any:
    """Start `lga ARGV` in a warm child; its stdout and stderr go to FOLDER/NAME.out / .err."""
    folder.mkdir(parents=True, exist_ok=True)
    out, err = folder / f"{name}.out", folder / f"{name}.err"
    log = None if count_log is None else str(count_log)
    proc = context().Process(target=_run, args=(argv, str(out), str(err), kill_at, fsize, log, pause_at))
    with _without_main():
        proc.start()
    proc.out, proc.err = out, err  # type: ignore[attr-defined]
    return proc


def start_watchdog_pair(pid_file: Path) -> Any:
    proc = context().Process(target=_fork_and_watch, args=(str(pid_file),))
    with _without_main():
        proc.start()
    return proc


def run(argv: list[str], folder: Path, name: str = "cmd", timeout: float = 120,
        **kwargs: Any) -> tuple[int, str, str]:
    """Run `lga ARGV` in a warm child to its end: (exit code, stdout, stderr)."""
    proc = start(argv, folder, name, **kwargs)
    proc.join(timeout)
    if proc.exitcode is None:
        proc.kill()
        proc.join()
        raise TimeoutError(f"lga {' '.join(argv)} ran over {timeout} s")
    return proc.exitcode, proc.out.read_text(), proc.err.read_text()
