"""The reproduce grid: records, resume after interruption, and Ray against the local backend."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from lga.cli.main import main
from lga.config import ModelConfig
from lga.data.format import checksum
from lga.data.generate import generate_demonstrations
from lga.errors import InputError
from lga.experiments.grid import DATA_SEED_OFFSET, GridConfig
from lga.experiments.records import done_cells
from lga.experiments.runner import reproduce
from lga.experiments.tables import markdown_table, summarise

TINY = GridConfig(methods=("bc", "lga"), demos=(20, 30), seeds=(0, 1), eval_episodes=10,
                  overrides=dict(iterations=2, max_iterations=None, steps_per_iteration=20, batch_size=256,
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
    # a grid with other settings in the same folder is summarised apart, and says which it is
    other = [{**r, "variant": "0badc0de", "normalised_reward": 0.0} for r in records]
    rows = summarise(records + other)
    assert len(rows) == 8 and all(r["seeds"] == 2 for r in rows)
    ours = records[0]["variant"]
    assert sorted(r.get("variant", "") for r in rows) == sorted([ours] * 4 + ["0badc0de"] * 4)
    assert markdown_table(rows).count("| default [0badc0de] |") == 4


def test_interrupted_sweep_resumes_and_skips_finished_cells(local_records, tmp_path: Path, monkeypatch):
    import lga.experiments.runner as ex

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


def test_cell_ids_cover_every_override():
    ids = {c.id for c in TINY.cells()}
    assert all(i.count("-") == 4 for i in ids)  # method-preset-n-s-variant
    other = dataclasses.replace(TINY, overrides={**TINY.overrides, "lr": 5e-3})
    assert not ids & {c.id for c in other.cells()}
    assert GridConfig().cells()[0].id == "oracle-default-n500-s0"  # the paper's settings: no suffix


def test_a_grid_with_more_demonstrations_keeps_every_finished_cell_on_its_data(tmp_path: Path):
    small = dataclasses.replace(TINY, methods=("bc",), seeds=(0,))
    first = reproduce(tmp_path, small, progress=False)
    bigger = dataclasses.replace(small, demos=(20, 30, 45))
    second = reproduce(tmp_path, bigger, progress=False)
    assert len(second) == 3
    by_cell = {r["cell"]: r for r in second}
    for r in first:  # the finished cells were kept, not retrained
        assert by_cell[r["cell"]] == r
    fresh = generate_demonstrations(45, seed=DATA_SEED_OFFSET)
    for r in second:  # and every record names the data it trained on: the seed's prefix
        assert r["data_sha256"] == checksum(fresh.subset(r["n_demos"]).unlabeled().arrays())
    assert len(json.loads((tmp_path / "grid.json").read_text())) == 2  # both invocations kept


def test_a_finished_cell_on_other_data_is_refused(tmp_path: Path, capsys):
    small = dataclasses.replace(TINY, methods=("bc",), seeds=(0,), demos=(20,))
    reproduce(tmp_path, small, progress=False)
    # Replace the seed's dataset by other data: the finished cell no longer matches it.
    generate_demonstrations(20, seed=7).save(tmp_path / "data" / "seed0.npz")
    record = (tmp_path / "cells").glob("*.json").__next__()
    before = record.read_bytes()
    with pytest.raises(InputError, match="trained on other data"):
        reproduce(tmp_path, small, progress=False)
    assert record.read_bytes() == before
    generate_demonstrations(10, seed=7).save(tmp_path / "data" / "seed0.npz")
    with pytest.raises(InputError, match="not the data this lga version generates"):
        reproduce(tmp_path, small, progress=False)


def test_a_grid_with_no_cells_is_refused(tmp_path: Path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--methods", "bc", "--presets", "paper"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no cells" in err and "--methods lga" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


TINY_CLI = ["--methods", "lga", "--demos", "30", "--seeds", "0", "--iterations", "6",
            "--steps-per-iteration", "40", "--batch-size", "256", "--hidden", "32",  # one EM start:
            "--eval-episodes", "10", "--restarts", "1", "--no-plot", "--quiet"]  # its checkpoints


def lga(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lga.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_a_cell_killed_mid_training_resumes_to_the_uninterrupted_record(tmp_path: Path):
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert lga("reproduce", "--out", str(full), *TINY_CLI).wait(timeout=300) == 0
    proc = lga("reproduce", "--out", str(cut), *TINY_CLI)
    deadline = time.monotonic() + 300
    metrics = None
    while time.monotonic() < deadline and proc.poll() is None:
        found = list((cut / "runs").glob("*/metrics.csv"))
        if found and len(found[0].read_text().splitlines()) >= 3:  # two EM steps checkpointed
            metrics = found[0]
            break
        time.sleep(0.02)
    assert metrics is not None and proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run = metrics.parent
    assert not (run / "model.pt").exists() and not list((cut / "cells").glob("*.json"))
    before = metrics.read_text().splitlines()
    assert 3 <= len(before) < 7
    assert lga("reproduce", "--out", str(cut), *TINY_CLI).wait(timeout=300) == 0
    # It resumed from its last EM step: the rows written before the kill (wall seconds
    # included, which a retraining would not reproduce) are still the first rows (the final
    # fit's row adds its own column).
    after = list(csv.DictReader(metrics.read_text().splitlines()))
    kept = [{k: v for k, v in row.items() if k != "final_fit"} for row in after[:len(before) - 1]]
    assert kept == list(csv.DictReader(before)) and after[-1]["final_fit"] == "1"
    a, b = (json.loads(next((d / "cells").glob("*.json")).read_text()) for d in (full, cut))
    assert stable([a]) == stable([b])
    wa, wb = (torch.load(d / "runs" / a["cell"] / "model.pt", weights_only=True)["model"]
              for d in (full, cut))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_tables_hold_records_from_an_older_lga_that_lack_a_newer_field(local_records, tmp_path: Path):
    import csv
    import shutil

    from lga.experiments.records import write_tables

    out, records = local_records
    copy = tmp_path / "R"
    shutil.copytree(out, copy)
    oldest = sorted((copy / "cells").glob("*.json"))[0]
    record = json.loads(oldest.read_text())
    del record["acc_near_switch"]  # a field lga added after this record was written
    oldest.write_text(json.dumps(record))
    tables = write_tables(copy)
    assert len(tables) == len(records)
    rows = list(csv.DictReader((copy / "results.csv").open()))
    assert len(rows) == len(records) and "acc_near_switch" in rows[0]
