"""The reproduce grid: records, resume after interruption, and Ray against the local backend."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lga.config import ModelConfig
from lga.experiments import GridConfig, done_cells, reproduce, summarise

TINY = GridConfig(methods=("bc", "lga"), demos=(20, 30), seeds=(0, 1), eval_episodes=10,
                  overrides=dict(iterations=2, steps_per_iteration=20, batch_size=256,
                                 model=ModelConfig(hidden=32)))
VOLATILE = {"train_seconds", "git_commit"}


def stable(records):
    return sorted(({k: v for k, v in r.items() if k not in VOLATILE} for r in records),
                  key=lambda r: r["cell"])


@pytest.fixture(scope="module")
def local_records(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    return out, reproduce(out, TINY, backend="local", workers=1, progress=False)


def test_grid_writes_one_record_per_cell(local_records):
    out, records = local_records
    assert len(records) == 8 and len({r["cell"] for r in records}) == 8
    assert (out / "results.csv").read_text().count("\n") == 9
    assert json.loads((out / "results.json").read_text()) == records
    rows = summarise(records)
    assert {(r["method"], r["n_demos"]) for r in rows} == {(m, n) for m in ("bc", "lga") for n in (20, 30)}
    assert all(r["seeds"] == 2 for r in rows)


def test_interrupted_sweep_resumes_and_skips_finished_cells(local_records, tmp_path: Path, monkeypatch):
    import lga.experiments as ex

    calls = []
    real = ex.run_cell

    def flaky(results, grid, cell):
        calls.append(cell.id)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the sweep is stopped in its third cell
        return real(results, grid, cell)

    monkeypatch.setattr(ex, "run_cell", flaky)
    with pytest.raises(KeyboardInterrupt):
        reproduce(tmp_path, TINY, progress=False)
    assert len(done_cells(tmp_path)) == 2 and not list((tmp_path / "cells").glob("*.tmp"))
    records = reproduce(tmp_path, TINY, progress=False)
    assert len(calls) == 3 + 6  # the two finished cells were not run again
    assert stable(records) == stable(local_records[1])


def test_ray_backend_gives_the_same_records_as_local(local_records, tmp_path: Path):
    pytest.importorskip("ray")
    records = reproduce(tmp_path, TINY, backend="ray", workers=2, progress=False)
    assert stable(records) == stable(local_records[1])


def test_local_process_pool_gives_the_same_records(local_records, tmp_path: Path):
    records = reproduce(tmp_path, TINY, backend="local", workers=2, progress=False)
    assert stable(records) == stable(local_records[1])
