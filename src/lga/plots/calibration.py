"""The reliability diagram of a posterior: how far lambda's confidence is a probability.

`build_reliability(lam, labels)` draws, per bin of max-prob confidence (lga.evaluation.reliability),
the share of (step, agent) pairs whose argmax goal is the hidden label against the bin's mean
confidence, over the diagonal a calibrated posterior would follow, with the pairs per bin
beneath; `fig_reliability` saves it. Labels are read for measurement only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from lga.evaluation import CALIBRATION_BINS, reliability
from lga.plots.style import STYLE, _new_figure, save_figure


def build_reliability(lam: np.ndarray, labels: np.ndarray, mask: np.ndarray | None = None,
                      bins: int = CALIBRATION_BINS, title: str | None = None) -> Figure:
    """The reliability diagram of goal weights against hidden labels.

    Args:
        lam: [M, H, N, K] goal weights (lga infer's posterior).
        labels: [M, H, N] hidden goals z^t.
        mask: [M, H] bool, the real steps (None: all).
        bins: equal-width bins of confidence on [0, 1].
        title: the figure's title (default: the ECE).

    Returns:
        The figure: accuracy against confidence per bin, and the pairs per bin (log scale).
    """
    rel = reliability(lam, labels, mask, bins)
    with mpl.rc_context(STYLE):
        fig = _new_figure(4.2, 4.6)
        top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1])
        filled = rel.count > 0
        centres = (rel.edges[:-1] + rel.edges[1:]) / 2
        width = np.diff(rel.edges)
        top.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
        top.bar(centres[filled], rel.accuracy[filled], width=width[filled] * 0.9, color="tab:blue",
                alpha=0.35, label="share right per bin")
        top.plot(rel.confidence[filled], rel.accuracy[filled], "o-", color="tab:blue", ms=4,
                 label="at the bin's mean confidence")
        top.set_ylim(0, 1.02)
        top.set_ylabel("accuracy (argmax = label)")
        top.legend(loc="upper left", frameon=False)
        top.set_title(title or f"expected calibration error {rel.ece:.4f}")
        bottom.bar(centres[filled], rel.count[filled], width=width[filled] * 0.9, color="0.5")
        bottom.set_yscale("log")
        bottom.set_ylabel("pairs")
        bottom.set_xlabel("confidence, max_k λ_ik^t")
        bottom.set_xlim(0, 1)
    return fig


def fig_reliability(lam: np.ndarray, labels: np.ndarray, out_dir: str | Path, mask: np.ndarray | None = None,
                    name: str = "fig_reliability") -> list[Path]:
    """Save `build_reliability` as out_dir/name.png and .pdf; returns the paths."""
    return save_figure(build_reliability(lam, labels, mask), out_dir, name)
