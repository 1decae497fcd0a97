"""The package's layers: library <- scenario <- paper <- cli, and no module uses another's
private names."""

from __future__ import annotations

import ast
from pathlib import Path

import prioqp_jax

ROOT = Path(prioqp_jax.__file__).parent
LAYER = {"scenario": 1, "paper": 2, "cli": 3}  # every other module: the library (0)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYER.get(parts[1], 0) if len(parts) > 1 else 0


def _imports(path: Path):
    """(imported module, imported names) for every prioqp_jax import in the file."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] == "prioqp_jax":
                yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "prioqp_jax":
                    yield a.name, []


MODULES = sorted(ROOT.rglob("*.py"))


def test_the_scan_sees_every_layer():
    layers = {_layer(_module_name(p)) for p in MODULES}
    assert layers == {0, 1, 2, 3}


def test_imports_point_from_cli_to_paper_to_library():
    wrong = []
    for path in MODULES:
        me = _module_name(path)
        for module, names in _imports(path):
            # `from prioqp_jax import paper` names the layer in the imported names
            targets = [module] + [f"{module}.{n}" for n in names if module == "prioqp_jax"]
            for t in targets:
                if _layer(t) > _layer(me):
                    wrong.append(f"{me} imports {t}")
    assert not wrong, wrong


def test_no_private_name_crosses_a_module_line():
    crossing = [f"{_module_name(p)}: from {m} import {n}"
                for p in MODULES for m, names in _imports(p) for n in names
                if n.startswith("_") and n != "__version__"]
    assert not crossing, crossing


def test_tests_benchmarks_and_scripts_use_public_names_only():
    outside = [p for d in ("tests", "benchmarks", "experiments", "tools")
               for p in sorted((ROOT.parent / d).glob("*.py"))]
    assert outside
    crossing = [f"{p.name}: from {m} import {n}" for p in outside
                for m, names in _imports(p) for n in names if n.startswith("_")]
    assert not crossing, crossing
