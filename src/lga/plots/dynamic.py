"""Figures of goals that change within an episode: accuracy around a switch of goal, and the
assignment over one episode of a dynamic scenario.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.plots.analysis import SWITCH_WINDOW, assignment_over_time, cell_runs, read_results, switch_accuracy
from lga.plots.paper import _draw_assignment
from lga.plots.style import STYLE, _new_figure, _series_style, save_figure, series_label
from lga.runs import load_run


def build_fig_switches(results_dir: str | Path, scenarios: Sequence[str] = ("swap", "relay")) -> Figure:
    """Accuracy of each method's assignment against the steps since (or before) a switch of goal,
    one panel per scenario with switches: where an episode-tied posterior must fail and a
    temporal one recovers.

    Args:
        results_dir: a `lga reproduce` results folder.
        scenarios: the scenarios to draw; those without runs are left out.

    Returns:
        The figure.

    Raises:
        InputError: none of the scenarios has a run.
    """
    curves = {sc: switch_accuracy(results_dir, sc) for sc in scenarios}
    curves = {sc: c for sc, c in curves.items() if c}
    if not curves:
        raise InputError("fig_switches: no runs on swap or relay data; run `lga reproduce --suite dynamic`")
    x = np.arange(SWITCH_WINDOW[0], SWITCH_WINDOW[1] + 1)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure(5.2 * len(curves), 4.2)
        axes = fig.subplots(1, len(curves), squeeze=False)[0]
        for ax, (scenario, by_method) in zip(axes, curves.items(), strict=True):
            for (method, preset), acc in sorted(by_method.items()):
                style = _series_style(method, preset)
                style["linestyle"] = {"episode": "--", "step": ":"}.get(preset, "-")
                if method == "hard-em-viterbi":
                    style["color"] = "tab:olive"
                ax.plot(x, acc, label=series_label(method, preset), linewidth=2, markersize=4, **style)
            ax.axvline(-0.5, color="0.5", linewidth=1)
            ax.set_title(f"{scenario}: accuracy around a switch")
            ax.set_xlabel("steps from the switch (0 = first step with the new goal)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(True, alpha=0.3)
        axes[0].set_ylabel("per-step assignment accuracy\n(each method's own assignment)")
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5), frameon=False)
        fig.suptitle("Goals that switch: accuracy against time since a switch "
                     "(training data, mean over seeds)")
    return fig


def fig_switches(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the switch figure (see `build_fig_switches`, swap and relay) as fig_switches.png / .pdf.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig_switches(results_dir), out_dir, "fig_switches")


def build_fig_dynamic_assignment(results_dir: str | Path, scenario: str, seed: int = 0,
                                 episode: int = 0) -> Figure:
    """lga's own posterior (its default preset's, e.g. the chain with its learned switch rate)
    and the per-step eq. (7) over one demonstration of `scenario`, beside the true goals.

    Args:
        results_dir: a `lga reproduce` results folder.
        scenario: the data's scenario.
        seed: the grid seed (the lga default-preset run on the most demonstrations is used).
        episode: the episode of the cell's dataset to show.

    Returns:
        The figure.

    Raises:
        InputError: no such run, or the episode or its labels missing.
    """
    what = f"fig_assignment_{scenario}"
    results = Path(results_dir)
    runs = cell_runs(results, "lga", seed, "default", scenario)
    if not runs:
        raise InputError(f"{what}: no lga run (default preset, seed {seed}) on {scenario} data")
    n_demos = max(runs)
    run = load_run(runs[n_demos])
    record = next(r for r in read_results(results) if str(r["cell"]) == runs[n_demos].name)
    demos = Demonstrations.load(results / str(record["dataset"]), field=f"{what}: dataset")
    if demos.hidden_assignments is None or not 0 <= episode < demos.n_episodes:
        raise InputError(f"{what}: episode {episode} with labels is not in {record['dataset']}")
    from lga.methods import inferred_assignment

    one = demos.subset(1, start=episode)
    own = inferred_assignment(run.scorer, run.config, one, run.method_state)[0]  # [H, N, K]
    step, _ = assignment_over_time(run.scorer, one, one_goal_per_agent=False)
    eps = run.method_state.get("eps")
    name = (f"lga's posterior ({run.config.posterior}" + (f", learned eps = {eps:.3f})" if
                                                         run.config.posterior == "chain" and eps else ")"))
    return _draw_assignment(step, own, demos.hidden_assignments[episode], name,
                            f"lga's inferred goals over one {scenario} demonstration (episode {episode}, "
                            f"seed {seed}; model trained on {n_demos} demonstrations)")


def fig_dynamic_assignment(results_dir: str | Path, out_dir: str | Path, scenario: str,
                           seed: int = 0) -> list[Path]:
    """Write `build_fig_dynamic_assignment` (episode 0) as fig_assignment_<scenario>.png / .pdf.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).
        scenario: the data's scenario.
        seed: the grid seed.

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig_dynamic_assignment(results_dir, scenario, seed), out_dir,
                       f"fig_assignment_{scenario}")
