"""Reading the Markdown tables of reports back (test-only)."""
from __future__ import annotations


def parse_md_table(text: str, title: str) -> list[list[str]]:
    """The body rows of the first pipe table after a line containing ``title`` (for tests)."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if title in ln)
    rows, seen = [], False
    for ln in lines[start + 1:]:
        if ln.startswith("|"):
            seen = True
            cells = [c.strip() for c in ln.strip().strip("|").split("|")]
            rows.append(cells)
        elif seen:
            break
    return rows[2:] if len(rows) >= 2 else []
