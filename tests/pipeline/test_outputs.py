"""Output directories appear whole: ``replace_dir`` swaps a finished directory with the old one
(no moment without one, no leftovers); ``rename_new`` never replaces anything that is there
(another run of the same name made it), not even an empty directory. Real directories."""
from __future__ import annotations

import pytest

from drivirl_nodes.pipeline.outputs import (
    atomic_dir,
    partial_path,
    rename_new,
    replace_dir,
    replaces,
)


def _tree(d):
    return sorted(p.name for p in d.iterdir())


def test_replace_dir_swaps_and_leaves_nothing_behind(tmp_path):
    final = tmp_path / "bag"
    final.mkdir()
    (final / "old.mcap").write_text("old")
    tmp = partial_path(final)
    tmp.mkdir()
    (tmp / "new.mcap").write_text("new")
    assert replace_dir(tmp, final) == final
    assert _tree(final) == ["new.mcap"] and _tree(tmp_path) == ["bag"]
    with atomic_dir(final) as t:               # the same through atomic_dir, over it again
        (t / "newer.mcap").write_text("x")
    assert _tree(final) == ["newer.mcap"] and _tree(tmp_path) == ["bag"]


@pytest.mark.parametrize("there", ["bag with files", "empty directory"])
def test_rename_new_never_replaces(tmp_path, there):
    final, tmp = tmp_path / "bag", tmp_path / ".bag.partial-1"
    final.mkdir()
    if there == "bag with files":
        (final / "metadata.yaml").write_text("theirs")
    tmp.mkdir()
    (tmp / "metadata.yaml").write_text("ours")
    with pytest.raises(FileExistsError):
        rename_new(tmp, final)
    assert (tmp / "metadata.yaml").read_text() == "ours"
    assert _tree(final) == ([] if there == "empty directory" else ["metadata.yaml"])
    assert rename_new(tmp, tmp_path / "other") == tmp_path / "other" and not tmp.exists()


def test_replaces_names_only_a_directory_with_something_in_it(tmp_path):
    final = tmp_path / "report"
    assert replaces(final) == ""                        # nothing there
    final.mkdir()
    assert replaces(final) == ""                        # an empty directory loses nothing
    (final / "report.md").write_text("old")
    assert replaces(final).startswith(" (replaced the one written 20")
