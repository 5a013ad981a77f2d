"""The library surface: `from lga import ...`, callable modules, py.typed, docstrings, pins."""

from __future__ import annotations

import inspect
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import lga

ROOT = Path(__file__).resolve().parents[1]


def test_the_surface_imports_and_calls(tmp_path: Path):
    from lga import Demonstrations, evaluate, generate_demonstrations, infer, preset_config, record, train

    demos = generate_demonstrations(4, seed=0)
    assert isinstance(demos, Demonstrations) and callable(record) and callable(evaluate)
    cfg = replace(preset_config("lga"), iterations=2, max_iterations=2, steps_per_iteration=5)
    result = train(demos, cfg, run_dir=tmp_path / "run")
    import lga.train as module  # the module keeps its own names

    again = module.train(demos, cfg)
    assert all(torch.equal(a, b) for a, b in zip(result.model.state_dict().values(),
                                                 again.model.state_dict().values(), strict=True))
    lam = infer(tmp_path / "run", demos)
    assert lam.shape == (4, 25, 3, 3) and np.allclose(lam.sum(-1), 1, atol=1e-5)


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


def test_surface_functions_document_args_and_returns():
    for name in ("train", "evaluate", "infer", "record", "generate_demonstrations"):
        obj = getattr(lga, name)
        fn = getattr(obj, name) if inspect.ismodule(obj) else obj
        doc = inspect.getdoc(fn) or ""
        assert "Args:" in doc and "Returns:" in doc, name
    for method in ("from_arrays", "load", "save"):
        doc = inspect.getdoc(getattr(lga.Demonstrations, method)) or ""
        assert "Args:" in doc and "Returns:" in doc, method

