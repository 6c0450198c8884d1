"""Imports run one way: scanmap core <- devices, scanmap core <- pipelines, and the commands (the CLI)
compose them all; devices and pipelines never import each other; no module imports itself round a
circle. Every import counts, also those inside functions (a late import is still a dependency)."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scanmap", "devices", "pipelines")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return mods


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Import nodes of a module, skipping `if TYPE_CHECKING:` blocks (annotations only)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            todo.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        todo.extend(ast.iter_child_nodes(node))


def _targets(node, module: str, is_pkg: bool, mods) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            parts = module.split(".")
            keep = len(parts) - node.level + (1 if is_pkg else 0)
            base = ".".join(parts[:keep] + ([base] if base else []))
        subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
        # `from pkg import submodule` depends on the submodule, not on the package's __init__
        names = subs if len(subs) == len(node.names) else [base] + subs
    out = []
    for n in names:
        while n and n not in mods:
            n = n.rpartition(".")[0]
        if n and n != module:
            out.append(n)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {d for node in _imports(ast.parse(p.read_text())) for d in _targets(node, m, p.name == "__init__.py", mods)}
            for m, p in mods.items()}


def _layer(module: str) -> str:
    if module.startswith("scanmap.commands") or module in ("scanmap.cli", "scanmap.__main__"):
        return "commands"
    return module.split(".")[0]


ALLOWED = {"scanmap": {"scanmap"}, "devices": {"scanmap", "devices"}, "pipelines": {"scanmap", "pipelines"},
           "commands": {"scanmap", "devices", "pipelines", "commands"}}


def test_layers_import_one_way():
    bad = [f"{m} -> {d}" for m, deps in sorted(_graph().items()) for d in sorted(deps)
           if _layer(d) not in ALLOWED[_layer(m)]]
    assert not bad, "imports against the layering (core <- devices, core <- pipelines, commands compose):\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return out


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_checker_sees_a_cycle_and_a_late_import():
    tree = ast.parse("def f():\n    from scanmap import importers\n")
    assert [n.module for n in _imports(tree)] == ["scanmap"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
