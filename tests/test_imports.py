"""The house reads top to bottom: imports only go down the layers, and no module imports itself back.

Read from the source (the AST), so it checks every import: at the top of a module, inside
functions, and module names handed to importlib as strings; importing ``a.b.c`` runs the
packages ``a`` and ``a.b`` too, so it imports them as well.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Folder of each installed package (pyproject's package-dir mapping).
FOLDERS = {"cspr_gym": ROOT / "cspr_gym", "cspr_gym.baselines": ROOT / "baselines", "cspr_gym.train": ROOT / "train"}
#: From the bottom up; a module may import its own layer and those below. A name stands for a
#: module and everything inside it. ``render`` draws an env's frame, so it sits below the envs.
LAYERS: list[tuple[str, ...]] = [
    ("cspr_gym", "cspr_gym._numba", "cspr_gym.params"),
    ("cspr_gym.physics",),
    (
        "cspr_gym.references",
        "cspr_gym.user_paths",
        "cspr_gym.sensors",
        "cspr_gym.disturbances",
        "cspr_gym.config",
        "cspr_gym.scenarios",
        "cspr_gym.render",
    ),
    ("cspr_gym.envs",),
    (
        "cspr_gym.wrappers",
        "cspr_gym.vec_wrappers",
        "cspr_gym.training_paths",
        "cspr_gym.bounded_residual",
        "cspr_gym.metrics",
        "cspr_gym.evaluation",
        "cspr_gym.plots",
        "cspr_gym.leaderboard_plots",
    ),
    ("cspr_gym.baselines",),
    ("cspr_gym.commands", "cspr_gym.train"),
    ("cspr_gym.cli",),
]
_MODULE_STRING = re.compile(r"cspr_gym(\.\w+)+")


def _modules() -> dict[str, Path]:
    found = {}
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join((package, *parts))
            if name not in found:  # baselines/ and train/ are not inside cspr_gym/, so no clash
                found[name] = path
    return found


def _imported_names(module: str, path: Path) -> set[str]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_STRING.fullmatch(node.value):
            names.add(node.value)
    return names


def _graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module → the modules of ours it imports (with the packages that importing them runs)."""
    edges: dict[str, set[str]] = {}
    for module, path in modules.items():
        targets: set[str] = set()
        for name in _imported_names(module, path):
            while name and name not in modules:  # ``pkg.mod.attr`` is the module ``pkg.mod``
                name = name.rpartition(".")[0]
            while name:  # and its parents run first
                if name != module and not module.startswith(name + "."):
                    targets.add(name)
                name = name.rpartition(".")[0]
        edges[module] = targets
    return edges


def _layer(module: str) -> int:
    best, depth = -1, -1
    for level, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and name.count(".") > depth:
                best, depth = level, name.count(".")
    return best


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                return path[path.index(t) :] + [t]
            if t not in state and (found := visit(t)):
                return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_every_module_has_a_layer() -> None:
    missing = sorted(m for m in _modules() if _layer(m) < 0)
    assert not missing, f"modules without a layer in tests/test_imports.py's LAYERS: {missing}"


def test_imports_only_go_down_the_layers() -> None:
    edges = _graph(_modules())
    upward = sorted(f"{m} -> {t}" for m, ts in edges.items() for t in ts if _layer(t) > _layer(m) >= 0)
    assert not upward, "imports from a lower layer to a higher one:\n" + "\n".join(upward)


def test_no_import_cycle() -> None:
    cycle = _cycle(_graph(_modules()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_checks_can_fail() -> None:
    # the graph sees a cycle and an upward import when there is one
    assert _cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]
    assert _layer("cspr_gym.envs.kernels") > _layer("cspr_gym.physics") > _layer("cspr_gym.params")
    edges = _graph(_modules())
    assert "cspr_gym.physics" in edges["cspr_gym.envs.kernels"]
    assert "cspr_gym.baselines.base" in edges["cspr_gym.baselines.mpc"]  # a relative import
