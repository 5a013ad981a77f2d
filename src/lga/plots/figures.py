"""Every figure of a `lga reproduce` results folder (`plot_all`)."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path

from lga.errors import InputError
from lga.plots.analysis import read_results
from lga.plots.dynamic import fig_dynamic_assignment, fig_switches
from lga.plots.paper import fig2, fig3, fig_assignment


def plot_all(results_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Fig. 2, Fig. 3 and the assignment figure of a results folder; returns the files written.

    `out_dir` defaults to RESULTS_DIR/figures. Fig. 2 needs only results.json (an InputError if
    it is missing); the others need models and data and are skipped, with a note on stderr,
    when those are missing. They use seed 0, or the smallest seed of the records.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: where the figures go; None: RESULTS_DIR/figures.

    Returns:
        Every file written (with dynamic-scenario records also the switch and per-scenario
        assignment figures).
    """
    results = Path(results_dir)
    records = read_results(results)
    out = Path(out_dir) if out_dir is not None else results / "figures"
    static = [r for r in records if r.get("scenario", "static") == "static"]
    paths = fig2(static, out) if static else []
    seeds = sorted({int(r["seed"]) for r in records})
    seed = 0 if 0 in seeds else seeds[0]
    others: list[tuple[str, Callable[[], list[Path]]]] = [
        ("fig3", lambda: fig3(results, out, seed=seed)),
        ("fig_assignment", lambda: fig_assignment(results, out, seed=seed))]
    dynamic = sorted({str(r["scenario"]) for r in records if r.get("scenario", "static") != "static"})
    if dynamic:
        others.append(("fig_switches", lambda: fig_switches(results, out)))
    for scenario in dynamic:
        others.append((f"fig_assignment_{scenario}", functools.partial(
            fig_dynamic_assignment, results, out, scenario, seed=seed)))
    for name, make in others:
        try:
            paths += make()
        except InputError as e:
            reason = str(e).removeprefix(f"{name}: ")
            print(f"note: skipped {name}: {reason}", file=sys.stderr)
    return paths
