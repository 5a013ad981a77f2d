"""Cell records: one JSON file per finished cell naming its dataset's SHA-256 and full config,
checked on reading; results.csv / results.json rebuilt from them; the grid log.
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from lga import __version__
from lga.config import (
    METHODS,
    PRESETS,
    Scenario,
)
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.errors import InputError
from lga.experiments.grid import Cell, GridConfig, _jsonable, dataset_path, record_path
from lga.io import atomic_write, sweep_temp
from lga.lock import hold
from lga.schema import NAN_OK, parse_json, require, validate
from lga.version import git_commit

RECORD_VERSION = 2  # records before this did not name their dataset
MAX_GRID_LOG_BYTES = 16 * 1024**2  # grid.json: a longer log is started afresh


def done_cells(results: Path) -> set[str]:
    """The ids of the cells with a record (not checked).

    Args:
        results: the results folder.

    Returns:
        The stems of RESULTS/cells/*.json.
    """
    return {p.stem for p in (results / "cells").glob("*.json")}


RECORD_SCHEMA: dict[str, Any] = {
    "cell": str, "method": str, "preset": str, "n_demos": int, "seed": int, "variant": str,
    **{k: NAN_OK for k in ("normalised_reward", "normalised_vs_zero", "success", "final_distance",
                           "collisions", "team_reward", "expert_team_reward", "expert_success",
                           "random_team_reward", "zero_team_reward", "acc_step", "acc_episode")},
    "iterations": int, "train_seconds": float, "data_sha256": str, "n_goals": int, "scenario": str,
    "dataset": str, "acc_near_switch": (float, None), "ece": (float, None),
    "record_version": int, "git_commit": str, "versions": str, "config": str,
}


RECORD_REQUIRED = ("cell", "method", "preset", "n_demos", "seed", "normalised_reward",
                   "normalised_vs_zero", "success", "acc_step", "acc_episode", "train_seconds")


MAX_RECORD_BYTES = 1024**2


def check_record(record: Any, where: str, fix: str) -> dict[str, Any]:
    """A cell record with every field the tables and figures read, of the right type.

    Args:
        record: a parsed record.
        where: its name in the message.
        fix: what the user should do, appended to the message.

    Returns:
        `record` itself, once it fits RECORD_SCHEMA, has RECORD_REQUIRED and a known method
        and preset.

    Raises:
        InputError: it does not.
    """
    validate(record, RECORD_SCHEMA, where, fix)
    require(record, RECORD_REQUIRED, where, fix)
    for key, allowed in (("method", METHODS), ("preset", PRESETS)):
        if record[key] not in allowed:
            raise InputError(f"{where}: {key}={record[key]!r} is none of {', '.join(allowed)}; {fix}")
    return record


def read_record(path: Path) -> dict[str, Any]:
    """Read and check one cell record (NaN accepted: accuracies of unlabelled data).

    Args:
        path: RESULTS/cells/<cell>.json.

    Returns:
        The record.

    Raises:
        InputError: unreadable, over 1 MiB, invalid JSON, or a record check_record refuses.
    """
    fix = "delete it to re-run that cell"
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_RECORD_BYTES + 1)
    except OSError as e:
        raise InputError(f"{path}: unreadable cell record ({e.strerror}); {fix}") from None
    if len(text) > MAX_RECORD_BYTES:
        raise InputError(f"{path}: cell record larger than 1 MiB; {fix}")
    return check_record(parse_json(text, f"{path}: damaged cell record", fix, nan_ok=True),
                        f"{path}: damaged cell record", fix)


def load_records(results: Path) -> list[dict[str, Any]]:
    """Every cell record of a results folder, checked.

    Args:
        results: the results folder.

    Returns:
        The records in file-name order.

    Raises:
        InputError: a damaged record.
    """
    return [read_record(p) for p in sorted((results / "cells").glob("*.json"))]


def check_finished(results: Path, grid: GridConfig, cells: list[Cell]) -> list[Cell]:
    """The cells still to run; a finished cell made on other data than the grid's is refused.

    Args:
        results: the results folder (its datasets prepared).
        grid: the grid.
        cells: the grid's cells.

    Returns:
        The cells without a record, in the given order.

    Raises:
        InputError: a record of an older version, or one whose data_sha256 is not that of the
            unlabelled data the grid gives the cell now.
    """
    todo = []
    datasets: dict[tuple[Scenario, int], Demonstrations] = {}
    for cell in cells:
        path = record_path(results, cell)
        if not path.is_file():
            todo.append(cell)
            continue
        record = read_record(path)
        key = (cell.scenario, cell.seed)
        if key not in datasets:
            datasets[key] = Demonstrations.load(dataset_path(results, cell.seed, grid, cell.scenario))
        want = checksum(datasets[key].subset(cell.n_demos).unlabeled().arrays())
        if record.get("record_version") != RECORD_VERSION or record.get("data_sha256") != want:
            raise InputError(f"{path}: this finished cell was trained on other data than the grid "
                             f"gives it now (seed {cell.seed}, {cell.n_demos} demonstrations); use a "
                             "new --out folder, or delete the cell's record and run folder")
    return todo


def write_tables(results: Path) -> list[dict[str, Any]]:
    """Rebuild results.csv and results.json from the cell records.

    Holds the results folder's lock (waiting for it), so concurrent grids do not interleave.

    Args:
        results: the results folder.

    Returns:
        The records written (none written when there are none).
    """
    with hold(results, "lga reproduce, tables", wait=True):
        return _write_tables(results)


def _write_tables(results: Path) -> list[dict[str, Any]]:
    records = load_records(results)
    if not records:
        return records
    # Records written by an older lga may lack a newer field: the header is the union, in order
    # of first appearance, and a missing value is an empty cell.
    fields = list(dict.fromkeys(key for record in records for key in record))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(records)
    with atomic_write(results / "results.csv", "w") as f:
        f.write(buf.getvalue())
    with atomic_write(results / "results.json", "w") as f:
        json.dump(records, f, indent=2)
    return records


def record_invocation(results: Path, grid: GridConfig) -> None:
    """Append this grid to RESULTS_DIR/grid.json, the list of every grid run into the folder.

    Args:
        results: the results folder.
        grid: the grid being run (written with its variant, lga version, commit and start time).
    """
    path = results / "grid.json"
    history: list[Any] = []
    if path.is_file():
        try:
            loaded = parse_json(path.read_bytes()[:MAX_GRID_LOG_BYTES + 1], "grid.json", "")
            history = loaded if isinstance(loaded, list) else [loaded]
        except (OSError, InputError):
            history = []  # the log is informational; a damaged (or huge, or deep) one is started afresh
    entry = {"grid": json.loads(json.dumps(asdict(grid), default=_jsonable)), "variant": grid.variant,
             "lga": __version__, "git_commit": git_commit(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    with atomic_write(path, "w") as f:
        json.dump([*history, entry], f, indent=2)


def sweep_results(results: Path) -> None:
    """Remove the temporary files killed processes left in a results folder (only ours).

    Args:
        results: the results folder: itself, cells/, data/ and every runs/<cell>/ are swept.
    """
    for folder in (results, results / "cells", results / "data"):
        sweep_temp(folder)
    runs = results / "runs"
    if runs.is_dir():
        for run in runs.iterdir():
            sweep_temp(run)
