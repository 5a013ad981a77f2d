"""The grid verbs: `lga reproduce`, `plot` and `demo`."""

from __future__ import annotations

import argparse
import time
from typing import Any

from lga.cli.common import RUN_FIELDS, check_dataset_size, env_changes
from lga.config import (
    TrainConfig,
)
from lga.errors import InputError
from lga.options import apply, given


def grid_configs(args: argparse.Namespace) -> list[Any]:
    """The grids to run: the paper's, the quick one or a suite's, with the user's options applied.

    Args:
        args: the parsed options of `lga reproduce`.

    Returns:
        The GridConfigs, in order.
    """
    from lga.experiments.grid import QUICK, SUITES, GridConfig

    if args.quick and args.suite is not None:
        raise InputError(f"--quick and --suite {args.suite}: give one (the quick grid and the suite are "
                         "different grids)")
    if args.address is not None and args.backend != "ray":
        raise InputError(f"--address {args.address[:60]}: joins a Ray cluster, so it needs --backend ray "
                         f"(the backend is {args.backend})")
    if args.suite is not None:
        return [grid_config(args, base) for base in SUITES[args.suite]]
    return [grid_config(args, QUICK if args.quick else GridConfig())]


def grid_config(args: argparse.Namespace, base: Any) -> Any:
    """One grid: `base` with the grid options, environment fields and training overrides given.

    Args:
        args: the parsed options of `lga reproduce`.
        base: a GridConfig (paper's, QUICK or a suite's).

    Returns:
        The GridConfig.

    Raises:
        InputError: a value a config refuses (checked before anything is written).
    """
    from lga.experiments.grid import GridConfig

    changes = given(args, GridConfig, skip=("overrides", "env"))
    env = env_changes(args, skip=("scenario",))
    if env:
        changes["env"] = {**base.env, **env}
    overrides = given(args, TrainConfig, skip=RUN_FIELDS)
    if overrides:
        model = overrides.pop("model", None)
        if model:
            overrides["model"] = apply(TrainConfig().model, model)
        changes["overrides"] = overrides
        apply(TrainConfig(), overrides)  # refuse a bad value before anything is written
    return apply(base, changes)


def cmd_reproduce(args: argparse.Namespace) -> None:
    """`lga reproduce`: run the grid(s) into --out, print the summary table and, unless
    --no-plot, write the figures.
    """
    from lga.experiments.runner import reproduce
    from lga.experiments.tables import markdown_table, summarise

    grids = grid_configs(args)
    for grid in grids:
        for scenario in grid.scenarios:
            check_dataset_size(max(grid.demos), grid.env_config(scenario), "--demos")
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    for grid in grids:
        records = reproduce(args.out, grid, backend=args.backend, workers=args.workers,
                            address=args.address, progress=not args.quiet)
    print(markdown_table(summarise(records)))
    print(f"{len(records)} cells in {args.out}/results.csv ({time.perf_counter() - t0:.0f} s this run)")
    if not args.no_plot:
        from lga.plots.figures import plot_all

        for path in plot_all(args.out):
            print(f"wrote {path}")


def cmd_plot(args: argparse.Namespace) -> None:
    """`lga plot RESULTS`: the figures of a results folder (lga.plots.figures.plot_all), or of
    one run folder its learning curves (lga.plots.curves) and, with --data, the reliability
    diagram of its posterior on that labelled dataset (lga.plots.calibration).
    """
    from lga.plots.curves import is_run_folder, plot_learning_curves

    if is_run_folder(args.results):  # one training run: its learning curves
        paths = plot_learning_curves(args.results, args.out)
        if args.data is not None:
            paths += _reliability(args.results, args.data, args.out)
        for path in paths:
            print(f"wrote {path}")
        return
    if args.data is not None:
        raise InputError(f"--data {args.data}: the reliability diagram is drawn for one run folder, and "
                         f"{args.results} is a results folder; give a run folder of lga train")
    from lga.plots.figures import plot_all

    for path in plot_all(args.results, args.out):
        print(f"wrote {path}")


def _reliability(run_dir: str, data: str, out: str | None) -> list[Any]:
    """The reliability diagram of the run's posterior on a labelled dataset, in out (RUN/figures)."""
    from pathlib import Path

    from lga.api import infer
    from lga.data.dataset import Demonstrations
    from lga.plots.calibration import fig_reliability
    from lga.runs import check_data_fits, check_decoder_fits, load_run

    run = load_run(run_dir)
    demos = Demonstrations.load(data)
    if demos.hidden_assignments is None:
        raise InputError(f"--data {data}: the reliability diagram needs the hidden labels and this "
                         "dataset has none; give a generated (labelled) dataset")
    check_data_fits(run.info, demos)
    check_decoder_fits(run.model.spec, demos)
    lam = infer(run, demos)  # [M, H, N, K]
    return fig_reliability(lam, demos.hidden_assignments, Path(out) if out else Path(run_dir) / "figures",
                           demos.step_mask())
