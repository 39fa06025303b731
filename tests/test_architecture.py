"""The package's shape: imports flow one way along the pipeline, with no cycle, and the light
entry points stay light.

The import graph is read from the source with ``ast``: every ``import`` and ``from ... import``
statement of every module under ``cdrloa/``, at module level or inside a function (a lazy import
is still a dependency), relative or absolute. ``from package import name`` counts as an import of
``package.name`` when that is a module, else of ``package``."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "cdrloa"

# The pipeline, upstream first: a module may import its own stage and earlier ones only.
STAGES = (
    ("", "util", "backend"),  # "": the package root (cdrloa/__init__.py: ENV_ID, register_env)
    ("fmi",),
    ("plant",),
    ("world",),
    ("env",),
    ("control",),
    ("agent",),
    ("training",),
    ("policy",),
    ("export",),
    ("cosim",),
    ("validate",),
    ("experiments",),
    ("testing", "pytest_plugin"),  # cdrloa/pytest_plugin.py: the plugin's old path
    ("cli",),
)
# (importer, imported) pairs allowed against the order: none
ALLOWED_UPWARD: set[tuple[str, str]] = set()


def _modules(package: Path = PACKAGE) -> dict[str, Path]:
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _base(module: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    package = package[: len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def import_graph(package: Path = PACKAGE, unknown: list | None = None) -> dict[str, set[str]]:
    """module -> the cdrloa modules it imports (anywhere in it); ``unknown`` collects the
    imports that name no module of the package (a lazy import gone stale)."""
    modules = _modules(package)
    root = package.name

    def known(name: str) -> str:
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        return name

    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _base(module, path, node)
                names = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                    for a in node.names
                ]
            else:
                continue
            names = [n for n in names if n == root or n.startswith(root + ".")]
            if unknown is not None:
                unknown += [f"{module}: {n}" for n in names if n not in modules]
            targets |= {known(n) for n in names}
        graph[module] = targets - {module}
    return graph


def stage(module: str) -> int:
    parts = module.split(".")
    first = parts[1] if len(parts) > 1 else ""
    for index, names in enumerate(STAGES):
        if first in names:
            return index
    raise AssertionError(f"{module} belongs to no stage: add its folder to STAGES")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def upward(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{a} (stage {STAGES[stage(a)][-1]}) imports {b} (stage {STAGES[stage(b)][-1]})"
        for a, targets in graph.items()
        for b in targets
        if stage(b) > stage(a) and (a, b) not in ALLOWED_UPWARD
    )


def test_the_graph_is_read_from_every_kind_of_import(tmp_path):
    """The reader itself: relative, absolute, function-level and package-submodule imports."""
    pkg = tmp_path / "cdrloa"
    (pkg / "a").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "__init__.py").write_text("")
    (pkg / "a" / "x.py").write_text("from . import y\nfrom ..b import thing\n")
    (pkg / "a" / "y.py").write_text("def f():\n    import cdrloa.c\n")
    (pkg / "b.py").write_text("from .a.x import name\n")
    (pkg / "c.py").write_text("import os\n")
    graph = import_graph(pkg)
    assert graph["cdrloa.a.x"] == {"cdrloa.a.y", "cdrloa.b"}
    assert graph["cdrloa.a.y"] == {"cdrloa.c"} and graph["cdrloa.b"] == {"cdrloa.a.x"}
    assert cycles(graph) == [["cdrloa.a.x", "cdrloa.b"]]


def test_every_import_of_the_package_names_one_of_its_modules():
    unknown: list[str] = []
    import_graph(unknown=unknown)
    assert unknown == []


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def test_imports_flow_one_way_along_the_pipeline():
    assert upward(import_graph()) == []


def test_every_module_has_a_stage():
    for module in import_graph():
        stage(module)


def _loaded(code: str) -> set[str]:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, check=True
    )
    return {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        ("cdrloa.training.config", {"torch"}),
        ("cdrloa.training.rundir", {"torch", "gymnasium", "fmpy"}),
        ("cdrloa.training.presets", {"torch"}),
        ("cdrloa.export", {"gymnasium", "fmpy"}),
        ("cdrloa.validate", {"torch"}),
        ("cdrloa.validate.command", {"torch"}),
        ("cdrloa.policy", {"torch"}),
        ("cdrloa.policy.onnx_policy", {"torch"}),
        ("cdrloa.env.observation", {"gymnasium", "fmpy", "torch"}),
        ("cdrloa.plant.model", {"fmpy", "gymnasium"}),
        ("cdrloa.control", {"gymnasium"}),
        ("cdrloa.cosim", {"torch", "gymnasium"}),
    ],
)
def test_light_modules_do_not_load_heavy_libraries(module, absent):
    assert not absent & _loaded(f"import {module}")
