"""Pins that tests and benchmarks use only public names of the project's modules: no
``from X import _name``, no ``module._name``, no ``monkeypatch.setattr(module, "_name", ...)``
of a guide_bench / gt_builder / metrics / reports module (a test's own helpers are its own).
What a test needs is made public in the library or reached through the public API."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("guide_bench", "gt_builder", "metrics", "reports")

# Uses left in modules other sessions were editing when the rule came; each is to be made
# public (or tested through the public API) there. The list must shrink, never grow: a fixed
# entry fails the test below until it is removed here.
KNOWN: dict[str, set[str]] = {}  # every test uses public names only


def _is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _dotted(node) -> list[str] | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        return [node.id, *reversed(parts)]
    return None


def _module_names(tree) -> dict[str, str]:
    """Local name -> the project module it is bound to (``import a.b as n``, ``from a import b``)."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES:
                    out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level \
                and node.module.split(".")[0] in PACKAGES:
            for a in node.names:
                if _is_module(f"{node.module}.{a.name}"):
                    out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def private_uses(source: str) -> list[tuple[int, str]]:
    """(line, dotted name) of every private project name a source uses."""
    tree = ast.parse(source)
    modules = _module_names(tree)
    out = []

    def module_of(node) -> str | None:
        chain = _dotted(node)
        if not chain or chain[0] not in modules:
            return None
        mod = ".".join([modules[chain[0]], *chain[1:]])
        return mod if _is_module(mod) else None

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level \
                and node.module.split(".")[0] in PACKAGES:
            for a in node.names:
                if _private(a.name) or any(_private(p) for p in node.module.split(".")):
                    out.append((node.lineno, f"{node.module}.{a.name}"))
        elif isinstance(node, ast.Attribute) and _private(node.attr) and (mod := module_of(node.value)):
            out.append((node.lineno, f"{mod}.{node.attr}"))
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") in ("setattr", "delattr") \
                and node.args:
            first = node.args[0]
            if isinstance(first, ast.Constant) and isinstance(first.value, str):  # setattr("pkg.mod._x", v)
                parts = first.value.split(".")
                if parts[0] in PACKAGES and _private(parts[-1]):
                    out.append((node.lineno, first.value))
            elif len(node.args) > 1 and isinstance(node.args[1], ast.Constant) \
                    and isinstance(node.args[1].value, str) and _private(node.args[1].value) \
                    and (mod := module_of(first)):
                out.append((node.lineno, f"{mod}.{node.args[1].value}"))
    return sorted(set(out))


def _sources() -> list[Path]:
    return sorted([*(ROOT / "tests").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")])


def test_tests_and_benchmarks_use_no_private_project_names():
    bad, fixed = [], []
    for p in _sources():
        rel = p.relative_to(ROOT).as_posix()
        found = {name for _, name in private_uses(p.read_text())}
        known = KNOWN.get(rel, set())
        bad += [f"{rel}:{line}: {name}" for line, name in private_uses(p.read_text()) if name not in known]
        fixed += [f"{rel}: {name} (remove it from KNOWN)" for name in sorted(known - found)]
    assert not bad, "private names used:\n" + "\n".join(bad)
    assert not fixed, "\n".join(fixed)


@pytest.mark.parametrize("source, want", [
    ("from metrics.bootstrap import _Prepared", ["metrics.bootstrap._Prepared"]),
    ("from metrics.bootstrap import bootstrap", []),
    ("from guide_bench.splat import kernels\nkernels._mul_box(1)", ["guide_bench.splat.kernels._mul_box"]),
    ("import guide_bench.splat.splatting as sp\nsp._compact", ["guide_bench.splat.splatting._compact"]),
    ("import metrics.analysis\nmetrics.analysis._box_visibility", ["metrics.analysis._box_visibility"]),
    ("from guide_bench.synth import dataset\ndef t(monkeypatch):\n"
     "    monkeypatch.setattr(dataset, '_part_path', None)", ["guide_bench.synth.dataset._part_path"]),
    ("def t(monkeypatch):\n    monkeypatch.setattr('guide_bench.splat.splatting._KEEP', 0)",
     ["guide_bench.splat.splatting._KEEP"]),
    ("from tests.build_gt_helpers import _helper\nimport numpy as np\nnp._x", []),  # not project modules
    ("import guide_bench\nguide_bench.__version__", []),  # dunders are public
    ("from guide_bench.commands._hidden import x", ["guide_bench.commands._hidden.x"]),
])
def test_the_checker_sees_private_uses(source, want):
    assert [name for _, name in private_uses(source)] == want
