"""The import graph points one way: functional -> memory -> envs -> policies -> modules ->
critic -> deploy -> cli (``keys`` and ``_io`` are shared by all), including imports made
inside functions."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "rts_torchrl"
#: layer of each subpackage / top-level module; a module may import its own layer and below
LAYERS = {"keys": 0, "_io": 0, "functional": 1, "memory": 2, "envs": 3, "policies": 4,
          "modules": 5, "critic": 6, "deploy": 7, "fleet": 8, "cli": 9, "__init__": 9}


def _layer_of(parts: list[str]) -> str:
    head = parts[0]
    return head[:-3] if head.endswith(".py") else head


def _imports(path: Path) -> set[str]:
    """The rts_torchrl layers ``path`` imports (top level and inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "rts_torchrl" and len(parts) > 1:
                found.add(parts[1])
    return found


def test_no_module_imports_a_layer_above_its_own():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).parts
        layer = _layer_of(list(rel))
        assert layer in LAYERS, f"{path}: not in the layer table"
        for target in _imports(path):
            if LAYERS[target] > LAYERS[layer]:
                upward.append(f"{'/'.join(rel)} imports rts_torchrl.{target}")
    assert not upward, "\n".join(upward)


def test_the_layer_table_names_every_subpackage():
    present = {p.name if p.is_dir() else p.stem for p in PACKAGE.iterdir()
               if (p.is_dir() and (p / "__init__.py").exists()) or p.suffix == ".py"}
    assert present == set(LAYERS)
