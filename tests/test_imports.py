"""Import hygiene of the package, read with ``ast``: no cycles, no arrow from a lower module upwards."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "uq4r"


def _module_name(path: Path) -> str:
    """Dotted name of a package file (``uq4r/eval/__init__.py`` -> ``uq4r.eval``)."""
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _all_modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


MODULES = _all_modules()


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """Absolute target of a (possibly relative) ``from ... import``."""
    if not node.level:
        return node.module or ""
    is_pkg = MODULES.get(module, Path()).name == "__init__.py"
    base = module.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _owner(name: str) -> str | None:
    """The package module a dotted import name lands in (longest known prefix)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in MODULES:
            return cand
    return None


def imports_of(module: str, source: str | None = None) -> list[tuple[str, bool]]:
    """(imported uq4r module, is_front_door) for every import in the file (or ``source``), nested ones included."""
    tree = ast.parse(MODULES[module].read_text() if source is None else source, filename=str(MODULES[module]))
    out: list[tuple[str, bool]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "uq4r" or alias.name.startswith("uq4r."):
                    target = _owner(alias.name)
                    if target:
                        out.append((target, target == "uq4r"))
        elif isinstance(node, ast.ImportFrom):
            src = _resolve(module, node)
            if not (src == "uq4r" or src.startswith("uq4r.")):
                continue
            for alias in node.names:
                sub = f"{src}.{alias.name}"
                if sub in MODULES:  # `from uq4r.eval import metrics` imports a submodule
                    out.append((sub, False))
                else:
                    target = _owner(src)
                    if target:
                        out.append((target, target == "uq4r"))
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the uq4r modules it imports (the package front door is not an edge target here)."""
    return {m: {t for t, _ in imports_of(m) if t != m} for m in MODULES}


# the entry layers, lowest first: a module of one may import the layers before it, never one after it
ENTRY_LAYERS = ("uq4r.lit", "uq4r.apps", "uq4r.sweep", "uq4r.cli")


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _is_upper(module: str) -> bool:
    """Modules allowed to import the front door / lit / apps / cli / sweep: the entry points themselves."""
    return (
        module in ("uq4r", "uq4r.__main__", "uq4r.predict")
        or any(_in(module, layer) for layer in ENTRY_LAYERS)
        or module.startswith("uq4r.benchmarks")
    )


def _find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    sccs: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        sccs.append(sorted(comp))
                continue
            if nxt not in graph:
                continue
            if nxt not in index:
                index[nxt] = low[nxt] = counter
                counter += 1
                stack.append(nxt)
                on_stack.add(nxt)
                work.append((nxt, iter(sorted(graph[nxt]))))
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
    return sccs


def _is_package_init(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def test_graph_sees_nested_and_relative_imports() -> None:
    """The walker finds imports inside functions (config -> registry is at the top, checkpoint nests)."""
    graph = import_graph()
    assert "uq4r.registry" in graph["uq4r.config"]
    assert "uq4r.io.state_dict" in graph["uq4r.factory"]  # imported inside load_model
    assert len(MODULES) > 40


def test_no_import_cycles() -> None:
    """No two uq4r modules import each other, directly or through others.

    A package's ``__init__`` importing its own submodules is not a cycle arrow back up: an edge into
    a package ``__init__`` from inside that package is dropped (Python loads the parent first anyway).
    """
    graph = import_graph()
    for mod, targets in graph.items():
        graph[mod] = {t for t in targets if not (_is_package_init(t) and mod.startswith(t + ".")) and t != "uq4r"}
    cycles = _find_cycles(graph)
    assert not cycles, "import cycles between uq4r modules: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_lower_modules_do_not_import_upwards() -> None:
    """Below lit/, apps/, sweep/, cli and the entry points nothing imports the front door or those upper modules."""
    bad = []
    for mod in MODULES:
        if _is_upper(mod):
            continue
        for target, front_door in imports_of(mod):
            if front_door:
                bad.append(f"{mod} imports the package front door `uq4r`")
            elif any(_in(target, layer) for layer in ENTRY_LAYERS):
                bad.append(f"{mod} imports {target}")
    assert not bad, "arrows from a lower module upwards:\n" + "\n".join(sorted(set(bad)))


def test_entry_layers_keep_their_order() -> None:
    """lit/ < apps/ < sweep/ < cli: training knows no app, an app no sweep, none of them the command line."""
    bad = []
    for mod in MODULES:
        own = [i for i, layer in enumerate(ENTRY_LAYERS) if _in(mod, layer)]
        if not own:
            continue
        for target, _ in imports_of(mod):
            later = [layer for layer in ENTRY_LAYERS[own[0] + 1 :] if _in(target, layer)]
            if later:
                bad.append(f"{mod} imports {target}")
    assert not bad, "arrows from an entry layer to a later one:\n" + "\n".join(sorted(set(bad)))


def _unit(module: str) -> str:
    """The top-level room a module belongs to: its subpackage (``uq4r.io``) or the root module itself."""
    return ".".join(module.split(".")[:2])


def test_no_cycles_between_subpackages() -> None:
    """Seen a package at a time (each subpackage one unit, each root module one), the imports form no loop."""
    graph: dict[str, set[str]] = {}
    for mod, targets in import_graph().items():
        graph.setdefault(_unit(mod), set()).update(_unit(t) for t in targets if t != "uq4r" and _unit(t) != _unit(mod))
    cycles = _find_cycles(graph)
    assert not cycles, "import cycles between uq4r subpackages: " + "; ".join(" <-> ".join(c) for c in cycles)


# what uq4r/io may import besides itself: it reads and writes files and builds no model
IO_MAY_IMPORT = {"uq4r.errors", "uq4r._version", "uq4r.config", "uq4r.registry"}


def test_io_builds_no_model() -> None:
    """uq4r/io imports only io, errors, the version, config and the registry (its config helpers); the model imports nothing of io (the factory
    loads published weights and checkpoints into it)."""
    graph = import_graph()
    bad = [
        f"{mod} imports {t}"
        for mod in MODULES
        if _in(mod, "uq4r.io")
        for t in graph[mod]
        if not _in(t, "uq4r.io") and t not in IO_MAY_IMPORT
    ]
    bad += [f"uq4r.model imports {t}" for t in graph["uq4r.model"] if _in(t, "uq4r.io") or t == "uq4r.factory"]
    assert not bad, "\n".join(sorted(bad))


def test_package_root_stays_small() -> None:
    """At most 10 modules at the package root; everything else sits in the package of its concern."""
    root = sorted(p.name for p in PKG.glob("*.py"))
    assert len(root) <= 10, f"{len(root)} modules at the uq4r root: {root}"


@pytest.mark.parametrize(
    "module, node_src, expect",
    [
        ("uq4r.eval.protocols", "from ..config import load_config", "uq4r.config"),
        ("uq4r.eval", "from .metrics import x", "uq4r.eval.metrics"),
        ("uq4r.data.sintel", "from . import sample", "uq4r.data"),
    ],
)
def test_relative_import_resolution(module: str, node_src: str, expect: str) -> None:
    """Relative imports resolve against the importing module's package."""
    node = ast.parse(node_src).body[0]
    assert isinstance(node, ast.ImportFrom)
    assert _resolve(module, node) == expect


def test_the_walker_flags_what_it_should():
    """Front-door imports are told from submodule imports; a planted cycle is found."""
    src = (
        "def f():\n"
        "    from uq4r import create_model\n"  # front door: create_model is no submodule
        "    import uq4r.eval.metrics\n"
        "    from uq4r import registry\n"  # a submodule
    )
    found = imports_of("uq4r.geometry", src)
    assert ("uq4r", True) in found and ("uq4r.eval.metrics", False) in found and ("uq4r.registry", False) in found
    assert _find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _find_cycles({"a": {"b"}, "b": set()}) == []
