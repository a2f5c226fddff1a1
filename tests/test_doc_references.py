"""Pins that the docs stand alone: no tracked .py or .md file refers to a file outside the
repository (a machine path, the spec pages the toolkit was written from, an .md page that is
not in the repository)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Pages the toolkit writes (report, ceiling) that the docs name; every other .md must be tracked.
WRITTEN_PAGES = {"report.md", "main.md", "ceiling.md", "comparison.md", "semantic.md", "semantic_distance.md"}
# A path of the machine the toolkit was written on (its datasets under /work/data, which the
# benchmarks read by default, are data, not documents). Split so this file does not match itself.
MACHINE_PATH = re.compile("/" + r"work/(?!data\b)")
SPEC_DIR = re.compile(r"(?<![\w/.-])shared/")  # `shared/X`, not a user's /shared/... example path
MD_NAME = re.compile(r"(?<![\w.-])([\w./-]*?)([\w-]+\.md)\b")


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "*.py", "*.md"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
        return [ROOT / p for p in out]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: every file of the tree
        return [p for ext in ("*.py", "*.md") for p in ROOT.rglob(ext) if ".git" not in p.parts]


def outside_references(text: str, known_md: set[str]) -> list[str]:
    """The references of ``text`` to files outside the repository, as found."""
    bad = [m.group(0) for m in MACHINE_PATH.finditer(text)] + [m.group(0) for m in SPEC_DIR.finditer(text)]
    for m in MD_NAME.finditer(text):
        name = m.group(2)
        if name not in known_md and name not in WRITTEN_PAGES:
            bad.append(m.group(0))
    return bad


def test_no_tracked_file_refers_outside_the_repository():
    files = tracked_files()
    known_md = {p.name for p in files if p.suffix == ".md"}
    bad = []
    for p in files:
        if p.resolve() == Path(__file__).resolve():  # its own examples of what it refuses
            continue
        for ref in outside_references(p.read_text(errors="replace"), known_md):
            bad.append(f"{p.relative_to(ROOT)}: {ref}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_outside_references():
    known = {"model.md", "README.md"}
    assert outside_references("see docs/model.md and README.md; writes OUT/report.md", known) == []
    assert outside_references("spec: MODEL.md section 3", known) == ["MODEL.md"]
    assert outside_references("the contract (MODEL_CONTRACT.md)", known) == ["MODEL_CONTRACT.md"]
    assert outside_references("`shared/spec/guide_state_dict.tsv`", known) == ["shared/"]
    assert outside_references("Path('/" + "work/x/y.tsv')", known) == ["/" + "work/"]
    assert outside_references("default /" + "work/data/val", known) == []
    assert outside_references("--nusc /shared/nuscenes", known) == []
