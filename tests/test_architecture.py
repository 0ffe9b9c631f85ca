"""The toolkit's layer order, enforced: lower layers never import higher ones, and no module imports cycle.

Layers, lowest first (a module may import from its own layer and any lower one):

    L0  toolkit (the package root), toolkit.errors, toolkit.geometry, toolkit.sources
    L1  toolkit.trajectory, toolkit.model      core values and the domain model (SensorDiagnostics, FuseResult, ...)
    L2  toolkit.ros                            generic ROS: message definitions, typestores, the one codec
    L3  toolkit.io                             bag / MCAP / TUM / .rrd reading and writing, the one topic reader
    L3b toolkit.lidar                          sensor formats: the HDL-32E packets and calibration
    L4  toolkit.ford                           Ford specifics: schema, scenario, synth, conversion policy
    L5  toolkit.sim                            perception simulator
    L5b toolkit.detect                         perception on LiDAR points: ground, clusters, boxes, association
    L6  toolkit.filter                         the EKF alone
    L7  toolkit.smooth                         the factor-graph smoother (gtsam, an optional extra)
    L8  toolkit.evaluate                       rpg-style evaluation
    L9  toolkit.record                         writers of results: .rrd, MCAP
    L10 toolkit.config, toolkit.fuse, toolkit.localize, toolkit.info   applications
    L11 toolkit.sweep
    L12 toolkit.cli, toolkit.__main__

What counts as an import: every `import` and `from ... import` statement anywhere in a module, at module
level, inside functions and inside `if TYPE_CHECKING:` blocks alike (a type-only import still couples
the modules, and would cycle the moment it became real). Relative imports are resolved. Imports named by
strings (`importlib.import_module(...)`) are not seen. `from pkg import name` is an import of the
submodule `pkg.name` when that module exists, else of the package's `__init__`.

Cycles: the graph of module -> imported module (the same edges) must have no strongly connected
component of more than one module, within a package and across packages. A package's `__init__` that
imports (re-exports) its own submodules is an ordinary edge: it is fine as long as no submodule
imports the package back.

The checker lives here (not in toolkit/); `test_checker_reports_*` run it on a small synthetic package
to show that it does fail on a backward import and on a cycle.
"""

from __future__ import annotations

import ast
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (layer name, module prefixes); index = layer number
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("toolkit", "toolkit.errors", "toolkit.geometry", "toolkit.sources")),
    ("model", ("toolkit.trajectory", "toolkit.model")),
    ("ros", ("toolkit.ros",)),
    ("io", ("toolkit.io",)),
    ("lidar", ("toolkit.lidar",)),
    ("ford", ("toolkit.ford",)),
    ("sim", ("toolkit.sim",)),
    ("detect", ("toolkit.detect",)),
    ("filter", ("toolkit.filter",)),
    ("smooth", ("toolkit.smooth",)),
    ("evaluate", ("toolkit.evaluate",)),
    ("record", ("toolkit.record",)),
    ("app", ("toolkit.config", "toolkit.perceive", "toolkit.fuse", "toolkit.localize", "toolkit.info")),
    ("sweep", ("toolkit.sweep",)),
    ("cli", ("toolkit.cli", "toolkit.__main__")),
)


@dataclass(frozen=True)
class Import:
    """One import of a package module by another: where it is written and what it resolves to."""

    source: str  # importing module, dotted
    target: str  # imported module, dotted
    path: Path
    line: int


def discover(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of `package` under `root`."""
    modules = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _resolve(name: str, modules: Mapping[str, Path]) -> str | None:
    """The longest prefix of `name` that is one of the package's modules (None: an outside import)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: Mapping[str, Path]) -> list[Import]:
    """Every import of a package module written anywhere in one file."""
    is_package = path.name == "__init__.py"
    here = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = here[: len(here) - node.level + 1]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                targets.append(sub if sub in modules else base)
        for name in targets:
            target = _resolve(name, modules)
            imp = Import(module, target, path, node.lineno) if target not in (None, module) else None
            if imp is not None and imp not in found:
                found.append(imp)
    return found


def layer_of(module: str, layers: Sequence[tuple[str, tuple[str, ...]]]) -> int | None:
    """The layer index of a module: its longest matching prefix decides (None: in no layer)."""
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(layers):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    return best


def strongly_connected(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one node (iterative Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        components.append(sorted(component))
    return sorted(components)


def check(root: Path, package: str, layers: Sequence[tuple[str, tuple[str, ...]]]) -> list[str]:
    """Every violation of the layer order and every import cycle in `package`, as readable lines."""
    modules = discover(root, package)
    problems = []
    edges: list[Import] = []
    for module, path in modules.items():
        if layer_of(module, layers) is None:
            problems.append(f"{path.relative_to(root)}: {module} is in no layer (add it to LAYERS)")
        edges.extend(imports_of(module, path, modules))
    for imp in edges:
        src, dst = layer_of(imp.source, layers), layer_of(imp.target, layers)
        if src is not None and dst is not None and dst > src:
            problems.append(
                f"{imp.path.relative_to(root)}:{imp.line}: {imp.source} (L{src} {layers[src][0]}) imports "
                f"{imp.target} (L{dst} {layers[dst][0]}), a higher layer"
            )
    graph: dict[str, set[str]] = {m: set() for m in modules}
    where: dict[tuple[str, str], Import] = {}
    for imp in edges:
        graph[imp.source].add(imp.target)
        where.setdefault((imp.source, imp.target), imp)
    for component in strongly_connected(graph):
        members = set(component)
        links = [
            f"{a} -> {b} ({where[a, b].path.relative_to(root)}:{where[a, b].line})"
            for a in component
            for b in sorted(graph[a] & members)
        ]
        problems.append(f"import cycle among {', '.join(component)}: " + "; ".join(links))
    return problems


def test_the_toolkit_follows_its_layer_order_without_cycles() -> None:
    problems = check(ROOT, "toolkit", LAYERS)
    assert not problems, "\n" + "\n".join(problems)


def _write(root: Path, files: Mapping[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


SYNTHETIC_LAYERS = (("low", ("pkg", "pkg.low")), ("high", ("pkg.high",)))


def test_checker_reports_a_backward_import_inside_a_function(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/low.py": "def f():\n    from pkg.high import thing\n    return thing\n",
            "pkg/high.py": "from pkg import low\nthing = 1\n",
        },
    )
    problems = check(tmp_path, "pkg", SYNTHETIC_LAYERS)
    assert any(p.startswith("pkg/low.py:2: pkg.low (L0 low) imports pkg.high (L1 high)") for p in problems), problems
    # low -> high (function body) and high -> low (module level) also form a cycle
    assert any(p.startswith("import cycle among pkg.high, pkg.low") for p in problems), problems


def test_checker_reports_a_cycle_through_relative_and_type_checking_imports(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/high/__init__.py": "from pkg.high import a\n",  # re-exporting a submodule: fine
            "pkg/high/a.py": "from .b import B\n",
            "pkg/high/b.py": """
                from typing import TYPE_CHECKING
                if TYPE_CHECKING:
                    from pkg.high.c import C
                B = 1
            """,
            "pkg/high/c.py": "from . import a\nfrom pkg import low\n",
            "pkg/low.py": "import os\n",
        },
    )
    problems = check(tmp_path, "pkg", SYNTHETIC_LAYERS)
    assert len(problems) == 1, problems
    assert problems[0].startswith("import cycle among pkg.high.a, pkg.high.b, pkg.high.c: "), problems
    assert "pkg.high.b -> pkg.high.c (pkg/high/b.py:4)" in problems[0]


def test_checker_accepts_a_clean_package_and_reports_an_unplaced_module(tmp_path: Path) -> None:
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/low.py": "import pkg\n",
            "pkg/high/__init__.py": "from pkg.high.a import A\nfrom . import a\n",
            "pkg/high/a.py": "from ..low import *\nA = 1\n",
        },
    )
    assert check(tmp_path, "pkg", SYNTHETIC_LAYERS) == []
    _write(tmp_path, {"pkg/other.py": "from pkg.high import a\n"})
    assert check(tmp_path, "pkg", SYNTHETIC_LAYERS[1:]) == [
        "pkg/__init__.py: pkg is in no layer (add it to LAYERS)",
        "pkg/low.py: pkg.low is in no layer (add it to LAYERS)",
        "pkg/other.py: pkg.other is in no layer (add it to LAYERS)",
    ]
