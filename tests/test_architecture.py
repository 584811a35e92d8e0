"""The house: subpackages that show the layers, no import circle, no module over 800 lines, and a
`retarget` that reads like the method."""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "usd_retarget"
ROOT = "usd_retarget"


def _modules() -> dict:
    """{dotted name: path} of every module of the package."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.with_suffix("").relative_to(PACKAGE.parent).parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def import_graph() -> dict:
    """{module: the modules it imports}, counting module-level and function-level imports alike,
    `from . import x` as module x when x is one, and the packages a module's import runs on the
    way (importing a.b.c from outside a.b runs a.b's __init__; from inside it, a.b is already
    running; the root package's is left out: it only registers the schema)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                parts = target.split(".")
                for k in range(2, len(parts) + 1):        # the packages on the way, then the module
                    step = ".".join(parts[:k])
                    if k == len(parts) or not (name == step or name.startswith(step + ".")):
                        edges.add(step)
        edges.discard(name)
        graph[name] = {e for e in edges if e in modules and e != ROOT}
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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


def test_no_import_circle():
    assert cycles(import_graph()) == []


def test_the_cycle_finder_sees_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = import_graph()
    assert "usd_retarget.geometry.com" in graph["usd_retarget.motion.curves"]    # a function-level import
    assert "usd_retarget.pipeline" in graph["usd_retarget.cli.run_cmd"]          # the package on the way


def test_subpackages_and_module_sizes():
    packages = [p.parent.name for p in PACKAGE.glob("*/__init__.py")]
    assert len(packages) >= 5, packages
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text().splitlines()) for p in PACKAGE.rglob("*.py")}
    assert {p: n for p, n in sizes.items() if n > 800} == {}


def test_retarget_reads_like_the_method():
    source = (PACKAGE / "pipeline" / "run.py").read_text()
    fn = next(n for n in ast.parse(source).body if isinstance(n, ast.FunctionDef) and n.name == "retarget")
    assert fn.end_lineno - fn.lineno + 1 < 80
    text = ast.get_source_segment(source, fn)
    assert "o.model ==" not in text and "articulated" not in text       # no branch on the model
