"""Matplotlib without a display, and one way to save a figure: shared by the report and the
learning curve (so neither imports the other)."""
from __future__ import annotations

from pathlib import Path


def agg():
    """pyplot on the Agg backend (no display needed, CI-safe)."""
    # deferred on purpose: the backend must be chosen before pyplot is imported, and matplotlib
    # (~1 s) is only needed when a report draws figures
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def save(fig, path: str | Path) -> Path:
    """Write a figure as PNG (110 dpi) and free it."""
    p = Path(path)
    fig.savefig(p, dpi=110)
    agg().close(fig)
    return p
