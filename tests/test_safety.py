"""Security: no verb follows a link where it writes inside a run folder, and no id or name makes
lga create anything outside the folder the user named."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from lga.cli.main import main
from lga.data.generate import generate_demonstrations

TINY = ["--iterations", "1", "--steps-per-iteration", "2", "--hidden", "8", "--quiet"]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return generate_demonstrations(4, seed=0).save(tmp_path_factory.mktemp("d") / "d.npz")


def listing(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_a_planted_lock_file_is_refused_and_its_target_kept(tmp_path: Path, data: Path, capsys, link: str):
    victim = tmp_path / "victim" / "precious.txt"
    victim.parent.mkdir()
    victim.write_text("keep me")
    run = tmp_path / "run"
    run.mkdir()
    (os.symlink if link == "symlink" else os.link)(victim, run / ".lock")
    code = main(["train", "--method", "bc", "--data", str(data), "--out", str(run), *TINY])
    err = capsys.readouterr().err
    assert code == 2 and ".lock" in err and len(err.strip().splitlines()) == 1, err
    assert victim.read_text() == "keep me"
    assert not (run / "config.json").exists()


@pytest.mark.parametrize("dataset_id", ["../../escape-v0", "ABSOLUTE", "no version", "a/../b-v0",
                                        "lga//x-v0", ".hidden-v0", "name"])
def test_an_export_id_outside_the_minari_root_creates_nothing(tmp_path: Path, data: Path, capsys,
                                                               dataset_id: str):
    pytest.importorskip("minari")
    root = tmp_path / "a" / "b" / "minari"
    root.mkdir(parents=True)
    dataset_id = dataset_id.replace("ABSOLUTE", str(tmp_path / "abs-v0"))
    before = listing(tmp_path)
    code = main(["export", str(data), "--to", "minari", "--dataset-id", dataset_id,
                 "--minari-root", str(root)])
    err = capsys.readouterr().err
    assert code == 2 and "--dataset-id" in err, err
    assert listing(tmp_path) == before


def test_an_import_id_outside_the_root_is_refused(tmp_path: Path, capsys):
    pytest.importorskip("minari")
    code = main(["import", "../../x-v0", "--from", "minari", "--minari-root", str(tmp_path),
                 "--out", str(tmp_path / "o.npz")])
    assert code == 2 and "DATASET" in capsys.readouterr().err
