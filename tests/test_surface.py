"""The library's entry points (lga.train, evaluate, infer, load), py.typed, and the torch pin."""

from __future__ import annotations

import inspect
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import lga

ROOT = Path(__file__).resolve().parents[1]


def test_the_entry_points_take_paths_or_objects(tmp_path: Path):
    demos = lga.generate_demonstrations(4, seed=0)
    path = demos.save(tmp_path / "d.npz")
    small = dict(iterations=2, max_iterations=2, steps_per_iteration=5)
    result = lga.train(path, "lga", out=tmp_path / "run", **small)
    again = lga.train(demos, replace(lga.preset_config("lga"), **small))
    assert all(torch.equal(a, b) for a, b in zip(result.model.state_dict().values(),
                                                 again.model.state_dict().values(), strict=True))
    run = lga.load(tmp_path / "run")
    assert run.config.method == "lga" and run.env == lga.EnvConfig() and lga.load(run) is run
    lam = lga.infer(tmp_path / "run", path)
    assert lam.shape == (4, 25, 3, 3) and np.allclose(lam.sum(-1), 1, atol=1e-5)
    np.testing.assert_array_equal(lam, lga.infer(run, demos))
    report = lga.evaluate(tmp_path / "run", episodes=3)  # the run's own env
    assert report["env"] == lga.EnvConfig().to_dict() and report["episodes"] == 3
    action = run.model.act(torch.zeros(1, 3, 8), torch.ones(1, 3, 2))
    assert action.shape == (1, 3, 2)


def test_the_entry_points_refuse_bad_arguments_with_the_clis_error(tmp_path: Path):
    demos = lga.generate_demonstrations(3, seed=0)
    run = tmp_path / "run"
    lga.train(demos, "bc", out=run, iterations=1, steps_per_iteration=2)
    for call, field in ((lambda: lga.evaluate(run, lga.EnvConfig(n_agents=5, n_goals=5), episodes=2), "env"),
                        (lambda: lga.train(demos, "nope"), "config"),
                        (lambda: lga.train(demos, "lga", lr=-1.0), "lr"),
                        (lambda: lga.train(demos, "lga", no_such_field=1), "no_such_field"),
                        (lambda: lga.infer(run, 42), "data"),
                        (lambda: lga.load(tmp_path / "nothing"), "nothing")):
        with pytest.raises(lga.InputError, match=field):
            call()


def test_the_entry_points_have_their_own_signatures_and_docs():
    for name, first in (("train", "data"), ("evaluate", "policy"), ("infer", "run"), ("load", "run")):
        fn = getattr(lga, name)
        assert inspect.isfunction(fn) and next(iter(inspect.signature(fn).parameters)) == first, name
        assert fn.__doc__ and fn.__module__ == "lga.api", name


def test_import_lga_is_light():
    code = "import sys, lga; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_py_typed_ships_and_torch_is_a_range():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert (ROOT / "src/lga/py.typed").is_file()
    assert "py.typed" in meta["tool"]["setuptools"]["package-data"]["lga"]
    deps = meta["project"]["dependencies"]
    torch_dep = next(d for d in deps if d.startswith("torch"))
    assert "==" not in torch_dep and any(d.startswith("pillow") for d in deps)
    assert "torch==" in (ROOT / "constraints.txt").read_text()



