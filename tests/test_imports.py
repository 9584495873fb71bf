"""The import graph of storm_jax, drawn from the source with `ast` (no module is imported).

The layers point down (issue "Architecture v3"): robot/, world/ and types at the bottom; costs/,
sampling, integrate, policy, refine, learned/ above them; tasks/ and perception; the controller,
baselines/ and ik; the plants (storm_jax.sim) and the closed loop; viz/ and the benchmark helpers
(storm_jax.bench); experiments/. A module imports only from its own floor or below, so the graph
has no cycle and nothing the controller imports is a plant, a viewer or MuJoCo.

Every `import` and `from ... import` counts, at module level and inside functions alike (an import
inside a function runs as soon as the function does; it hides an edge, it does not remove it).
An edge goes to the module an import names: `import storm_jax.a.b` and `from storm_jax.a.b import
x` give storm_jax.a.b; `from storm_jax.a import b`, where storm_jax/a/b.py exists, gives
storm_jax.a.b; importing a package gives its __init__ (named by the package). Relative imports are
resolved against the importing module's package. Imports of other libraries are kept by their
top-level name (`from mujoco import mjx` gives mujoco).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "storm_jax"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """{dotted module name: file} for every .py file below `root` (a package's __init__.py is
    named by the package)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _package_of(module: str, path: Path) -> str:
    """The package a relative import in `module` counts from."""
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def _resolve_relative(module: str, path: Path, level: int, name: str | None) -> str:
    base = _package_of(module, path).split(".")
    if level - 1 > len(base) - 1:
        raise ValueError(f"{path}: relative import beyond the top-level package")
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(storm_jax modules, other libraries' top-level names) imported anywhere in `path`."""
    internal: set[str] = set()
    external: set[str] = set()

    def add(target: str) -> None:
        if target == PACKAGE or target.startswith(PACKAGE + "."):
            # `import storm_jax.a.b.c` where c is a name, not a module, cannot happen; a from-import
            # of a missing module is a bug the test should show, so it is kept as named.
            internal.add(target)
        else:
            external.add(target.split(".")[0])

    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            source = (_resolve_relative(module, path, node.level, node.module) if node.level
                      else node.module)
            assert source is not None, f"{path}:{node.lineno}: unresolvable import"
            if source == "__future__":
                continue
            named_modules = [f"{source}.{alias.name}" for alias in node.names
                             if f"{source}.{alias.name}" in modules]
            for target in named_modules:
                add(target)
            if len(named_modules) < len(node.names):  # some names are attributes of `source`
                add(source)
    internal.discard(module)
    return internal, external


def import_graph(root: Path = ROOT) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """({module: storm_jax modules it imports}, {module: other libraries it imports})."""
    modules = module_files(root)
    internal, external = {}, {}
    for module, path in modules.items():
        internal[module], external[module] = imports_of(module, path, modules)
    return internal, external


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as [a, b, ..., a], or None (iterative depth-first search)."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    for start in sorted(graph):
        if colour[start] != WHITE:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        colour[start] = GREY
        while stack:
            node, children = stack[-1]
            for child in children:
                if colour.get(child, BLACK) == GREY:
                    path = [entry for entry, _ in stack]
                    return path[path.index(child):] + [child]
                if colour.get(child) == WHITE:
                    colour[child] = GREY
                    stack.append((child, iter(sorted(graph[child]))))
                    break
            else:
                colour[node] = BLACK
                stack.pop()
    return None


def reachable(graph: dict[str, set[str]], start: str) -> dict[str, str | None]:
    """{module reachable from `start`: the module that first imported it} (start maps to None)."""
    parent: dict[str, str | None] = {start: None}
    frontier = [start]
    while frontier:
        node = frontier.pop()
        for child in sorted(graph.get(node, ())):
            if child not in parent:
                parent[child] = node
                frontier.append(child)
    return parent


def _chain(parent: dict[str, str | None], module: str) -> str:
    links = [module]
    while parent[links[-1]] is not None:
        links.append(parent[links[-1]])
    return " -> ".join(reversed(links))


def test_graph_sees_every_module_and_both_kinds_of_import():
    # The parser itself: function-level imports, from-imports of submodules and relative imports
    # all make edges (the test below would pass vacuously if they did not).
    internal, external = import_graph()
    assert f"{PACKAGE}.controller" in internal and f"{PACKAGE}.robot.chain" in internal
    assert f"{PACKAGE}.robot.chain" in internal[f"{PACKAGE}.controller"]
    assert "jax" in external[f"{PACKAGE}.controller"]
    # storm_jax.robot.chain imports yourdfpy inside the function that builds a chain
    assert "yourdfpy" in external[f"{PACKAGE}.robot.chain"]
    # storm_jax.sim's __init__ re-exports its submodules: a package import names the package
    assert f"{PACKAGE}.sim.plant" in internal[f"{PACKAGE}.sim"]


def test_parser_on_a_made_up_package(tmp_path):
    package = tmp_path / PACKAGE
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text("from . import leaf\n")
    (package / "sub" / "leaf.py").write_text(
        "def f():\n    from ..top import name\n    import mujoco.mjx\n")
    (package / "top.py").write_text("from storm_jax.sub import leaf, attribute\nname = 1\n")
    internal, external = import_graph(package)
    assert internal[f"{PACKAGE}.sub"] == {f"{PACKAGE}.sub.leaf"}
    assert internal[f"{PACKAGE}.sub.leaf"] == {f"{PACKAGE}.top"}
    assert external[f"{PACKAGE}.sub.leaf"] == {"mujoco"}
    # `leaf` is a submodule, `attribute` a name of the package's __init__
    assert internal[f"{PACKAGE}.top"] == {f"{PACKAGE}.sub", f"{PACKAGE}.sub.leaf"}
    assert find_cycle(internal) == [f"{PACKAGE}.sub", f"{PACKAGE}.sub.leaf", f"{PACKAGE}.top", f"{PACKAGE}.sub"]
    (package / "top.py").write_text("name = 1\n")
    assert find_cycle(import_graph(package)[0]) is None


def test_no_import_cycle():
    internal, _ = import_graph()
    cycle = find_cycle(internal)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("layer", ["controller", "baselines"])
def test_controllers_import_no_plant_viewer_or_mujoco(layer):
    # the MPC and the baselines sit below the plants: the OSC is handed M(q) by the plant layer
    internal, external = import_graph()
    parent = reachable(internal, f"{PACKAGE}.{layer}")
    upward = [module for module in sorted(parent) if module.split(".")[1:2] in (["sim"], ["viz"], ["bridge"])]
    assert not upward, f"storm_jax.{layer} reaches the plant, bridge or viewer layer:\n" + "\n".join(
        _chain(parent, module) for module in upward)
    via_mujoco = [module for module in sorted(parent) if "mujoco" in external[module]]
    assert not via_mujoco, f"storm_jax.{layer} reaches MuJoCo:\n" + "\n".join(
        _chain(parent, module) + " -> mujoco" for module in via_mujoco)
