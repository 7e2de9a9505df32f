"""The report's human-likeness box plot (``hl_boxplot_<mode>.png``): its method labels must
not overlap one another (issue 22: with the seven methods they ran into each other)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from drivirl_nodes.pipeline import figures, report


def test_hl_boxplot_x_labels_do_not_overlap(tmp_path, monkeypatch):
    figs = []
    real_save = figures.save

    def keep(fig, path):
        fig.canvas.draw()
        figs.append([t.get_window_extent() for t in fig.axes[0].get_xticklabels()
                     if t.get_text()])
        return real_save(fig, path)
    monkeypatch.setattr(figures, "save", keep)
    rng = np.random.default_rng(0)
    names = ("personalized", "shrunk", "general", "idm", "idm_mobil", "idm_mobil_calibrated",
             "constant_velocity")
    out = report.plot_hl_box({k: rng.uniform(0.5, 3.0, 20) for k in names},
                             tmp_path / "hl_boxplot_clean.png")
    assert Path(out).stat().st_size > 0
    boxes = figs[0]
    assert len(boxes) == len(names)
    for a, b in zip(boxes, boxes[1:]):
        assert not a.overlaps(b), (a, b)
