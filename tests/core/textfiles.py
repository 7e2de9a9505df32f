"""Writing small test input files, plain or gzipped by suffix."""
from __future__ import annotations

import gzip
from pathlib import Path


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``; a ``.gz`` suffix writes it gzipped."""
    if path.suffix == ".gz":
        with gzip.open(path, "wt") as fh:
            fh.write(text)
    else:
        path.write_text(text)
    return path
