"""Docs the code cites live in the repo: every ``method §N.M`` / ``architecture §N`` citation in
code, config, tests, scripts and the README names an anchor of docs/method.md or
docs/architecture.md, and nothing cites files outside the repository (the notes, the design
text or the pitfall codes P1-P23 of earlier notes; docs/method.md §19 maps those codes)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = {"method": ROOT / "docs" / "method.md", "architecture": ROOT / "docs" / "architecture.md"}
PREFIX = {"method": "m", "architecture": "a"}
CITATION = re.compile(r"\b(method|architecture)(?:\.md)?((?:[ ,\-–]*§\d+(?:\.\d+)?)+)")
OUTSIDE = re.compile(r"\bP(?:[1-9]|1\d|2[0-3])\b|reference-method|DESIGN(?:\.md)? *§|DESIGN\.md"
                     r"|reference §|\.\./shared|shared/notes|ROS2_FROM_PYPI|anchors\.md")


def cited_files() -> list[Path]:
    """What a user of drivirl reads: sources, config, tests, scripts, README (not the venv)."""
    files = [ROOT / "README.md", *sorted((ROOT / "ros2_ws").glob("*.py"))]
    for top, pattern in (("src", "*.py"), ("tests", "*.py"), ("config", "*.yaml")):
        files += sorted(p for p in (ROOT / top).rglob(pattern)
                        if not any(part in {"build", "install", ".venv"} for part in p.parts))
    return [p for p in files if p.resolve() != Path(__file__).resolve()]


def anchors(doc: str) -> set[str]:
    return set(re.findall(r'<a id="([^"]+)"></a>', DOCS[doc].read_text()))


def citations(text: str) -> list[tuple[str, str]]:
    """(doc, anchor) of every citation in text: 'method §4.2, §7.1' gives m4.2 and m7.1."""
    out = []
    for doc, refs in CITATION.findall(text):
        out += [(doc, PREFIX[doc] + n) for n in re.findall(r"§(\d+(?:\.\d+)?)", refs)]
    return out


def test_citation_parser():
    """The parser reads lists and ranges, so the checks below can fail."""
    assert citations("see docs/method.md §4, §12.1 and method §7-§9; architecture §7.1") == [
        ("method", "m4"), ("method", "m12.1"), ("method", "m7"), ("method", "m9"),
        ("architecture", "a7.1")]
    assert OUTSIDE.search("guarded (P5)") and OUTSIDE.search("DESIGN §7")
    assert not OUTSIDE.search("P(human) and P_s(j), P30")


def test_every_citation_resolves():
    known = {doc: anchors(doc) for doc in DOCS}
    bad, n = [], 0
    for path in cited_files():
        for doc, anchor in citations(path.read_text(errors="replace")):
            n += 1
            if anchor not in known[doc]:
                bad.append(f"{path.relative_to(ROOT)}: {doc} §{anchor[1:]}")
    assert n >= 40, n          # the code does cite the docs (a parser that finds none fails)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("doc", sorted(DOCS))
def test_docs_cross_references_resolve(doc):
    """Inside a doc, a bare §N.M means its own sections."""
    text = DOCS[doc].read_text()
    own = {a[1:] for a in anchors(doc)}
    refs = set(re.findall(r"§(\d+(?:\.\d+)?)", text))
    refs -= {r for d, a in citations(text) for r in [a[1:]] if d != doc}
    assert refs and refs <= own, sorted(refs - own)


def test_method_maps_every_pitfall_code():
    """The old codes P1-P23 each map to a section that exists."""
    text = DOCS["method"].read_text()
    rows = dict(re.findall(r"^\| P(\d+) \|[^|]*\| (.*) \|$", text, flags=re.M))
    assert sorted(map(int, rows)) == list(range(1, 24))
    own = anchors("method")
    for code, where in rows.items():
        targets = re.findall(r"\(#(m[\d.]+)\)", where)
        assert targets and set(targets) <= own, (code, where)


def test_nothing_cited_outside_the_repo():
    bad = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
           for p in cited_files()
           for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
           if OUTSIDE.search(line)]
    assert not bad, "\n".join(bad)
