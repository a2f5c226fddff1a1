"""Pins the package layers (docs/architecture.md): no module imports a package above its own layer."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("guide_bench", "gt_builder", "metrics", "reports")

# (module prefix, layer); the longest matching prefix wins.
LAYER_OF = (
    ("guide_bench", "core"),  # the bare package: __version__ only
    ("guide_bench.core", "core"),
    ("guide_bench.formats", "formats"),
    ("guide_bench.results", "reports"),  # run folders as frames, and their pictures (reports.show)
    ("guide_bench.splat", "splat"),
    ("guide_bench.synth", "synth"),
    ("guide_bench.baseline", "baseline"),
    ("guide_bench.baseline_semantic", "baseline"),
    ("gt_builder", "gt_builder"),
    ("metrics", "metrics"),
    ("guide_bench.model", "model"),
    ("guide_bench.evaluation", "evaluation"),
    ("reports", "reports"),
    ("guide_bench.demo", "demo"),
    ("guide_bench.commands", "cli"),
    ("guide_bench.cli", "cli"),
    ("guide_bench.__main__", "cli"),
)
# What each layer may import: foundations < file formats < engines (independent of each other)
# < the model and the reports < the demo's chain < the CLI.
ENGINES = ("splat", "synth", "baseline", "gt_builder", "metrics")
ALLOWED = {
    "core": {"core"},
    "formats": {"core", "formats"},
    **{e: {"core", "formats", e} for e in ENGINES},
    "model": {"core", "formats", "splat", "gt_builder", "model"},
    "reports": {"core", "formats", "metrics", "reports"},
    "evaluation": {"core", "formats", "splat", "metrics", "evaluation"},
    # the demo's chain runs commands only through the callable the CLI hands it
    "demo": {"core", "formats", *ENGINES, "model", "reports", "evaluation", "demo"},
    "cli": {"core", "formats", *ENGINES, "model", "reports", "evaluation", "demo", "cli"},
}
# Third-party packages only some layers may import.
RESTRICTED = {"torch": {"model", "cli"}}


def layer_of(module: str) -> str | None:
    matches = [(len(prefix), layer) for prefix, layer in LAYER_OF
               if module == prefix or module.startswith(prefix + ".")]
    return max(matches)[1] if matches else None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _exists(module: str) -> bool:
    p = ROOT.joinpath(*module.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imported_modules(source: str, module: str, is_package: bool) -> list[str]:
    """Every module a source imports, at any depth (function-level imports included)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:  # `from pkg import submodule` imports the submodule
                out.append(f"{base}.{a.name}" if _exists(f"{base}.{a.name}") else base)
    return out


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    own = layer_of(module)
    bad = []
    for imp in imported_modules(source, module, is_package):
        top = imp.split(".")[0]
        if top in RESTRICTED and own not in RESTRICTED[top]:
            bad.append(f"{module} ({own}) imports {imp}")
        other = layer_of(imp) if top in PACKAGES else None
        if other is not None and other not in ALLOWED[own]:
            bad.append(f"{module} ({own}) imports {imp} ({other})")
    return bad


def project_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_has_a_layer():
    missing = [module_name(p) for p in project_modules() if layer_of(module_name(p)) is None]
    assert not missing


def test_no_module_imports_a_layer_above_or_beside_its_own():
    bad = []
    for p in project_modules():
        bad += violations(p.read_text(), module_name(p), p.name == "__init__.py")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("module, source, n_bad", [
    ("metrics.occupancy", "from guide_bench.formats.predictions import SamplePrediction", 0),
    ("guide_bench.formats.predictions", "from metrics.data_classes import OccupancyStats", 1),
    ("metrics.occupancy", "def f():\n    from guide_bench.splat import splat_instances", 1),
    ("gt_builder.build", "import torch", 1),
    ("reports.tables", "from guide_bench.model import net", 1),
    ("guide_bench.model.net", "import torch\nfrom guide_bench.splat import splatting", 0),
    ("guide_bench.core.protocol", "from guide_bench import __version__", 0),
    ("guide_bench.splat.fine_gt", "from . import splatting\nfrom ..formats import gt_store", 0),
    ("guide_bench.splat.fine_gt", "from ..synth import world", 1),
])
def test_the_checker_sees_violations(module, source, n_bad):
    assert len(violations(source, module)) == n_bad


def test_every_test_module_says_what_it_pins():
    missing = [p.name for p in sorted((ROOT / "tests").glob("test_*.py"))
               if not ast.get_docstring(ast.parse(p.read_text()))]
    assert not missing


def test_shipped_packages_never_import_tests_or_benchmarks():
    bad = []
    for p in project_modules():
        for imp in imported_modules(p.read_text(), module_name(p), p.name == "__init__.py"):
            if imp.split(".")[0] in ("tests", "benchmarks"):
                bad.append(f"{module_name(p)} imports {imp}")
    assert not bad


# Where the default protocol may be chosen: the CLI (from --protocol or the default) and the loader.
PROTOCOL_CHOOSERS = ("guide_bench.commands", "guide_bench.cli", "guide_bench.__main__",
                     "guide_bench.core.protocol")


def protocol_defaults(source: str, module: str) -> list[str]:
    """Where a source picks a protocol itself: a ``protocol`` parameter with a default, or a
    call of load_protocol."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            defaults = dict(zip([x.arg for x in pos][len(pos) - len(a.defaults):], a.defaults))
            defaults.update({x.arg: d for x, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None})
            if "protocol" in defaults:
                bad.append(f"{module}.{node.name} (line {node.lineno}): protocol has a default")
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) \
                == "load_protocol":
            bad.append(f"{module} (line {node.lineno}): calls load_protocol")
    return bad


def test_library_functions_take_the_protocol_explicitly():
    """Below the CLI no code chooses a protocol: a ``protocol`` parameter has no default and
    nothing calls load_protocol (the commands load it from --protocol or the default and pass it
    down; a custom protocol is then honoured everywhere)."""
    bad = []
    for p in project_modules():
        mod = module_name(p)
        if not any(mod == c or mod.startswith(c + ".") for c in PROTOCOL_CHOOSERS):
            bad += protocol_defaults(p.read_text(), mod)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("source, n_bad", [
    ("def f(x, protocol=None):\n    pass", 1),
    ("def f(x, *, protocol=None, y=1):\n    pass", 1),
    ("def f(x, protocol, y=1):\n    pass", 0),
    ("def f(x, *, protocol, y=1):\n    pass", 0),
    ("from guide_bench.core.protocol import load_protocol\np = load_protocol()", 1),
    ("import guide_bench.core.protocol as P\ndef f():\n    return P.load_protocol('x')", 1),
    ("def f(protocol):\n    return protocol.grid", 0),
])
def test_the_protocol_checker_sees_defaults(source, n_bad):
    assert len(protocol_defaults(source, "m")) == n_bad


def import_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports (any depth, TYPE_CHECKING blocks included)."""
    names = {module_name(p) for p in project_modules()}
    graph = {}
    for p in project_modules():
        mod = module_name(p)
        graph[mod] = {imp for imp in imported_modules(p.read_text(), mod, p.name == "__init__.py")
                      if imp in names and imp != mod}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_cycles_between_project_modules():
    cycles = import_cycles(import_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_finder_sees_a_type_checking_cycle():
    a = ("from typing import TYPE_CHECKING\n"
         "if TYPE_CHECKING:\n    from gt_builder.loaders import SampleInput\n")
    graph = {"gt_builder.box_geometry": set(imported_modules(a, "gt_builder.box_geometry", False)),
             "gt_builder.loaders": {"gt_builder.box_geometry"}, "gt_builder.build": {"gt_builder.loaders"}}
    assert import_cycles(graph) == [["gt_builder.box_geometry", "gt_builder.loaders"]]
    graph["gt_builder.loaders"] = set()
    assert import_cycles(graph) == []
