"""The package's folders are its data flow: each sub-package imports only those below it,
the module graph has no cycle, and imports sit at module level.

Layers, lowest first: base modules (errors, pytree, linalg, config, limits,
compilation_cache, progress) -> model -> control -> design -> search -> io -> the CLI.
Every ``import`` in every module (function-level ones included) is read with :mod:`ast`
into the real module graph: an edge ``a -> b`` for each jbeam module ``b`` that ``a``
imports (and ``b``'s parent sub-package, whose ``__init__`` runs first). The root
package is left out as a target: its ``__init__`` re-exports the public names of every
layer, and is imported before any of them.
"""

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jbeam"
LAYERS = ["base", "model", "control", "design", "search", "io", "cli"]
TOP_LEVEL_RANK = {"cli": 6, "__main__": 6, "__init__": 6}

#: function-level jbeam imports that are allowed, with the reason; every other import of
#: a jbeam module inside a function fails :func:`test_no_unlisted_function_level_imports`
ALLOWED_FUNCTION_IMPORTS = {
    # the command line starts fast: `jbeam --help` and a mistyped option must not pay
    # for importing JAX, cvxpy and matplotlib; each command imports what it runs
    "jbeam.cli": "start-up time of the command line (every command imports its own stage)",
    "jbeam.__main__": "python -m jbeam: the same lazy entry point as the console script",
}


def _rank(module: str) -> int:
    """Layer rank of ``jbeam.<...>`` (a dotted module name)."""
    parts = module.split(".")
    if len(parts) == 1:
        return LAYERS.index("cli")
    head = parts[1]
    if head in LAYERS:
        return LAYERS.index(head)
    return TOP_LEVEL_RANK.get(head, 0)


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    name = ".".join(rel.parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def _sources() -> dict[str, str]:
    """``{module name: source}`` of every module of the package."""
    return {_module_name(p): p.read_text() for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(source: str):
    """``(line, imported module, inside a function)`` for every import in ``source``;
    ``from jbeam.x import y`` also yields ``jbeam.x.y`` (y may be a module)."""
    tree = ast.parse(source)
    in_function = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function |= {id(n) for n in ast.walk(node)}
    for node in ast.walk(tree):
        inner = id(node) in in_function
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, inner
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"relative import at line {node.lineno}"
            yield node.lineno, node.module, inner
            for alias in node.names:
                yield node.lineno, f"{node.module}.{alias.name}", inner


def module_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """The import graph ``{module: modules it imports}`` over the modules of ``sources``."""
    graph = {name: set() for name in sources}
    for name, source in sources.items():
        for _, mod, _ in _imports(source):
            parts = mod.split(".")
            for i in range(2, len(parts) + 1):       # the module and its sub-packages
                target = ".".join(parts[:i])
                if target in sources and target != name and target != "jbeam":
                    if not name.startswith(target + "."):     # a package's own module
                        graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def function_level_imports(sources: dict[str, str]) -> list[tuple[str, int, str]]:
    """``(module, line, imported)`` of each jbeam import inside a function, outside
    :data:`ALLOWED_FUNCTION_IMPORTS`."""
    return sorted({(name, line, mod) for name, src in sources.items()
                   if name not in ALLOWED_FUNCTION_IMPORTS
                   for line, mod, inner in _imports(src)
                   if inner and (mod == "jbeam" or mod.startswith("jbeam."))
                   and mod in sources})


SOURCES = _sources()


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_module_imports_only_layers_below(name):
    """Reference: the layer order of the README's data flow; no module imports from a
    layer above its own."""
    own = _rank(name)
    bad = [(line, mod) for line, mod, _ in _imports(SOURCES[name])
           if mod.startswith("jbeam.") and _rank(mod) > own]
    assert not bad, (f"{name} (layer {LAYERS[own]}) imports from above: "
                     + ", ".join(f"{m} (line {l}, layer {LAYERS[_rank(m)]})" for l, m in bad))


def test_the_module_graph_has_no_cycle():
    """Reference: Tarjan's strongly connected components of the real import graph (every
    import, function-level ones included, within a layer too)."""
    assert cycles(module_graph(SOURCES)) == []


def test_no_unlisted_function_level_imports():
    """Reference: ALLOWED_FUNCTION_IMPORTS - a jbeam import inside a function is a hidden
    edge of the graph (it hid two cycles once); each allowed one has its reason."""
    assert function_level_imports(SOURCES) == []


def test_a_real_bad_import_is_caught():
    """The checks fail on real modules edited to import badly: loop.py importing the
    certificate (a cycle through certify -> loop), a function-level import in modal.py,
    and a two-module cycle inside the base layer's config package."""
    edited = dict(SOURCES)
    edited["jbeam.design.loop"] += "\nfrom jbeam.design.certify import certify\n"
    assert any({"jbeam.design.loop", "jbeam.design.certify"} <= set(c)
               for c in cycles(module_graph(edited)))
    edited = dict(SOURCES)
    edited["jbeam.model.modal"] += ("\ndef _late():\n"
                                    "    from jbeam.model.assembly import assemble\n")
    assert ("jbeam.model.modal", edited["jbeam.model.modal"].count("\n"),
            "jbeam.model.assembly") in function_level_imports(edited)
    edited = dict(SOURCES)
    edited["jbeam.config.schema"] += "\nfrom jbeam.config.parse import load_config\n"
    assert any({"jbeam.config.schema", "jbeam.config.parse"} <= set(c)
               for c in cycles(module_graph(edited)))
    assert _rank("jbeam.search.optimize") > _rank("jbeam.model.modal")


def test_the_readme_data_flow_names_every_module_in_its_layer():
    """README's data-flow block lists, on each layer's line, exactly the modules that
    live in that layer's folder (base: the top-level modules below the CLI)."""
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
