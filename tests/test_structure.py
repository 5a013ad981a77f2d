"""The package's shape: imports point one way, the method registry matches the config, a
user's own method object trains through the shared trainer."""

from __future__ import annotations

import ast
import subprocess
import typing
from pathlib import Path
from typing import Any

import torch

from lga.config import METHODS, MethodName, ModelConfig, preset_config
from lga.data.generate import generate_demonstrations
from lga.experiments.records import git_commit
from lga.methods import REGISTRY
from lga.methods.base import Assignment, Loss, TrainingData, uniform_weights
from lga.models import GaussianPolicy
from lga.trainer import train

SRC = Path(__file__).resolve().parents[1] / "src"


def import_graph(src: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports (anywhere in its body, functions included)."""
    modules = {".".join(p.relative_to(src).with_suffix("").parts).removesuffix(".__init__"): p
               for p in src.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1]
                                    + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                # A module importing its own package's __init__ (for a submodule) is no edge.
                if target and target != name and not name.startswith(target + "."):
                    graph[name].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str]:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        state[m] = 2
        stack.pop()
        return []

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return []


def test_no_import_cycle_among_the_package_modules():
    graph = import_graph(SRC)
    assert "lga.trainer" in graph and "lga.methods.base" in graph["lga.methods.lga"]
    assert find_cycle(graph) == [], " -> ".join(find_cycle(graph))


def test_the_cycle_finder_sees_a_cycle(tmp_path: Path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import x\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import a\n")
    assert find_cycle(import_graph(tmp_path)) in (["pkg.a", "pkg.b", "pkg.a"], ["pkg.b", "pkg.a", "pkg.b"])


def test_registry_names_exactly_the_configured_methods():
    assert set(REGISTRY) == set(METHODS) == set(typing.get_args(MethodName))


class NearestGoal:
    """A user's method: train each agent on the goal closest to where it ends the episode."""

    loss: Loss = "mse"

    def __init__(self) -> None:
        self.calls = 0

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        self.calls += 1
        t, n, k = data.shape
        pos = data.obs[:, :, 2:4].view(data.n_episodes, data.horizon, n, 2)[:, -1]  # [M, N, 2]
        goals = data.goals.view(data.n_episodes, data.horizon, k, 2)[:, -1]  # [M, K, 2]
        z = torch.cdist(pos, goals).argmin(-1).repeat_interleave(data.horizon, dim=0)  # [T, N]
        return Assignment(torch.nn.functional.one_hot(z, k).float())

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


def test_train_accepts_a_users_own_method():
    demos = generate_demonstrations(20, seed=3)
    cfg = preset_config("bc", iterations=2, steps_per_iteration=10, model=ModelConfig(hidden=16))
    method = NearestGoal()
    ours = train(demos, cfg, method=method)
    assert method.calls == 2
    bc = train(demos, cfg)
    assert not torch.equal(ours.model.net[0].weight, bc.model.net[0].weight)
    assert uniform_weights(TrainingData.from_demonstrations(demos)).shape == (20 * 25, 3, 3)


def test_git_commit_names_only_lgas_own_checkout(tmp_path: Path):
    here = git_commit()
    assert here == "unknown" or len(here.removesuffix("-dirty")) == 40
    other = tmp_path / "other"
    (other / "lga").mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(other)], check=True)
    assert git_commit(other / "lga") == "unknown"  # another repository's HEAD is not ours
    (tmp_path / "bare" / "lga").mkdir(parents=True)
    assert git_commit(tmp_path / "bare" / "lga") == "unknown"


def test_designs_table_names_every_package_and_module():
    """DESIGN.md's table of the layers stays true: each package and top-level module is in it."""
    root = Path(__file__).resolve().parents[1]
    design = (root / "DESIGN.md").read_text()
    table = "\n".join(line for line in design.splitlines() if line.startswith("| `"))
    src = root / "src" / "lga"
    names = [p.name + "/" for p in src.iterdir() if p.is_dir() and (p / "__init__.py").exists()]
    names += [p.name for p in src.glob("*.py") if p.name != "__init__.py"]
    missing = [n for n in names if f"`{n}`" not in table]
    assert not missing, f"DESIGN.md's table lacks {missing}"
