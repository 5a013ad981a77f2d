"""What every figure shares: the style, colours and markers per method, a headless Figure, and
the atomic save as PNG and PDF.

Every figure is drawn on a bare `Figure` with the Agg canvas (no pyplot, no display, no global
figure state).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lga.config import ORACLES
from lga.env.pettingzoo import landmark_color
from lga.io import atomic_write

FORMATS = ("png", "pdf")


DPI = 150


# Font sizes chosen so that the figures stay legible when scaled to one column of a paper.
STYLE: dict[Any, Any] = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 9,
         "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 12,
         "axes.spines.top": False, "axes.spines.right": False}


METHOD_COLORS = {"lga": "tab:blue", "bc": "tab:orange", "hard-em": "tab:green", "oracle": "black",
                 "oracle-nll": "dimgray"}


PRESET_COLORS = {("lga", "paper"): "tab:purple"}


# Reference-line notes: a light box over the CI bands (zorder 1), under the data lines (zorder 2).
NOTE_BOX = {"facecolor": "white", "edgecolor": "none", "alpha": 0.75, "pad": 1.0}


# A white outline keeps the red contact crosses apart from a red (landmark 0) path under them.
CONTACT_HALO = [patheffects.Stroke(linewidth=4, foreground="white"), patheffects.Normal()]


def _new_figure(width: float, height: float) -> Figure:
    """A bare Figure on the Agg canvas: no pyplot state, no display needed."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out_dir: str | Path, name: str) -> list[Path]:
    """Write `fig` as out_dir/name.png and out_dir/name.pdf, each atomically; returns the paths.

    The PDF's creation date is left out so that the same figure gives the same bytes.

    Args:
        fig: the figure.
        out_dir: the folder (created).
        name: the file stem.

    Returns:
        [out_dir/name.png, out_dir/name.pdf].
    """
    out = Path(out_dir)
    paths = []
    for ext in FORMATS:
        path = out / f"{name}.{ext}"
        metadata = {"CreationDate": None} if ext == "pdf" else None
        with atomic_write(path) as f:
            fig.savefig(f, format=ext, dpi=DPI, metadata=metadata)
        paths.append(path)
    return paths


def _rgb(index: int) -> tuple[float, float, float]:
    """The landmark colour of the PettingZoo renderer (and the GIFs) as matplotlib RGB."""
    r, g, b = landmark_color(index)
    return r / 255, g / 255, b / 255


def series_label(method: str, preset: str) -> str:
    """Legend label of one (method, preset): the method alone for the default preset.

    Args:
        method: the method name.
        preset: the preset name.

    Returns:
        "lga" or "lga (paper preset)".
    """
    return method if preset == "default" else f"{method} ({preset} preset)"


PRESET_MARKERS = {"default": "o", "episode": "s", "step": "^", "paper": "D"}


def _series_style(method: str, preset: str) -> dict[str, Any]:
    color = PRESET_COLORS.get((method, preset), METHOD_COLORS.get(method, "tab:gray"))
    dashed = method in ORACLES
    return {"color": color, "linestyle": "--" if dashed else "-",
            "marker": PRESET_MARKERS.get(preset, "s")}
