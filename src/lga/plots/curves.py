"""One run's learning curves (`lga plot RUN`): what metrics.csv records per EM step, one panel
per quantity, against the EM step.
"""

from __future__ import annotations

import math
from pathlib import Path

from lga.config import EM_METHODS
from lga.errors import InputError
from lga.plots.style import STYLE, _new_figure, save_figure
from lga.runs import CONFIG, TrainConfig, read_metrics, read_run_info

# (column of metrics.csv, panel title, log scale); panels whose column holds no finite value are left out
PANELS = (("log_evidence", "log evidence log p(a | o, G)", False), ("objective", "M-step objective", False),
          ("acc_step", "accuracy (hidden labels)", False), ("switch_rate", "switch rate per step", True),
          ("changed", "share of goals changed", True), ("seconds", "seconds (cumulative)", False))


def is_run_folder(path: str | Path) -> bool:
    """Whether `path` is a training run's folder (it has config.json).

    Args:
        path: any path.

    Returns:
        True for a folder holding config.json.
    """
    return (Path(path) / CONFIG).is_file()


def _points(rows: list[dict[str, float]], key: str, log: bool) -> list[tuple[float, float]]:
    return [(r["iteration"], r[key]) for r in rows
            if math.isfinite(r.get(key, math.nan)) and (not log or r[key] > 0)]


def plot_learning_curves(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """The run's learning curves as out_dir/learning_curves.png and .pdf: one panel per quantity
    of metrics.csv against the EM step (a final fit's row is not an EM step and is left out).

    Args:
        run_dir: a run folder (finished, interrupted or running: what metrics.csv holds so far).
        out_dir: the figure folder; None: RUN/figures.

    Returns:
        The files written.

    Raises:
        InputError: not a run folder, damaged metrics, or no EM step recorded yet.
    """
    import matplotlib

    run = Path(run_dir)
    cfg = TrainConfig.from_dict(read_run_info(run)["train"])
    rows = read_metrics(run) if (run / "metrics.csv").is_file() else []
    rows = [r for r in rows if not r.get("final_fit")]
    if not rows or "iteration" not in rows[0]:
        raise InputError(f"RUN {run}: no EM step recorded yet (metrics.csv is empty); plot it once "
                         "training has run a step")
    panels = [(key, title, log) for key, title, log in PANELS if _points(rows, key, log)]
    cols = min(len(panels), 3)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure(3.2 * cols, 2.6 * math.ceil(len(panels) / cols))
        axes = fig.subplots(math.ceil(len(panels) / cols), cols, squeeze=False).ravel()
        for ax, (key, title, log) in zip(axes, panels, strict=False):
            ax.plot(*zip(*_points(rows, key, log), strict=True), marker="o", ms=3, color="tab:blue",
                    label="per step" if key == "acc_step" else None)
            if key == "acc_step" and _points(rows, "acc_episode", False):
                ax.plot(*zip(*_points(rows, "acc_episode", False), strict=True), marker="s", ms=3,
                        color="tab:gray", label="per episode")
                ax.legend(loc="best")
            if log:
                ax.set_yscale("log")
            ax.set_title(title)
            ax.set_xlabel("EM step" if cfg.method in EM_METHODS else "iteration")
        for ax in axes[len(panels):]:
            ax.set_visible(False)
        fig.suptitle(f"{run.name}: {cfg.method} ({cfg.preset})")
        return save_figure(fig, out_dir if out_dir is not None else figures_folder(run), "learning_curves")


def figures_folder(run: Path) -> Path:
    """RUN/figures, refused when it is a link or a file (lga writes through no link in a run folder)."""
    folder = run / "figures"
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise InputError(f"{folder}: is a link or not a folder; lga writes a run's figures only into a "
                         "folder of its own: remove it, or give --out")
    return folder
