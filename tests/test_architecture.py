"""The package's folders are its data flow: each sub-package imports only those below it.

Layers, lowest first: base modules (errors, pytree, config, plausibility, limits,
compilation_cache) -> model -> control -> design -> search -> io -> the CLI. Every
``import`` in every module (function-level ones included) is read with :mod:`ast`.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jbeam"
LAYERS = ["base", "model", "control", "design", "search", "io", "cli"]
TOP_LEVEL_RANK = {"cli": 6, "__main__": 6, "__init__": 6}


def _rank(module: str) -> int:
    """Layer rank of ``jbeam.<...>`` (a dotted module name)."""
    parts = module.split(".")
    if len(parts) == 1:
        return LAYERS.index("cli")
    head = parts[1]
    if head in LAYERS:
        return LAYERS.index(head)
    return TOP_LEVEL_RANK.get(head, 0)


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import at line {node.lineno}"
            yield node.lineno, node.module
            if node.module == "jbeam":
                for alias in node.names:
                    yield node.lineno, f"jbeam.{alias.name}"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    return ".".join(rel.parts)


MODULES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: _module_name(p))
def test_module_imports_only_layers_below(path):
    name = _module_name(path)
    if name.endswith(".__init__"):
        name = name[: -len(".__init__")]
    own = _rank(name)
    bad = [(line, mod) for line, mod in _imports(path)
           if mod.startswith("jbeam.") and _rank(mod) > own]
    assert not bad, (f"{name} (layer {LAYERS[own]}) imports from above: "
                     + ", ".join(f"{m} (line {l}, layer {LAYERS[_rank(m)]})" for l, m in bad))


def test_the_layer_test_can_fail():
    """A module in `model` that imported `jbeam.search.optimize` would be reported."""
    assert _rank("jbeam.search.optimize") > _rank("jbeam.model.modal")
    assert _rank("jbeam.cli") > _rank("jbeam.io.plots") > _rank("jbeam.config")


def test_the_readme_data_flow_names_every_module_in_its_layer():
    """README's data-flow block lists, on each layer's line, exactly the modules that
    live in that layer's folder (base: the top-level modules below the CLI)."""
    import re

    text = (PACKAGE.parent / "README.md").read_text()
    block = text.split("## The data flow", 1)[1].split("```", 2)[1]
    listed, layer = {}, None
    for line in block.strip().splitlines():
        if not line.startswith(" "):             # a new layer; indented lines continue it
            layer, _, line = line.partition(" ")
            listed[layer] = set()
        listed[layer] |= set(re.findall(r"[a-z_]+", re.sub(r"\([^)]*\)", "", line)))
    for layer in ("model", "control", "design", "search", "io"):
        real = {p.stem for p in (PACKAGE / layer).glob("*.py") if p.stem != "__init__"}
        assert listed.get(layer) == real, (layer, listed.get(layer), real)
    base = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__", "__main__", "cli"}
    base |= {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()
             and p.name not in LAYERS}
    assert listed.get("base") == base, (listed.get("base"), base)
