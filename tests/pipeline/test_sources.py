"""The source registry: built-in kinds, their state filters, data names and location rules."""
from __future__ import annotations

import pytest

from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.pipeline import sources


def test_state_filter_for_the_replay(i80_path) -> None:
    src = sources.load_source(i80_path, smoothing="causal")
    assert src.tracks.meta["smoothing"] == "causal" and "causal" in src.label
    assert sources.load_source(i80_path).tracks.meta["smoothing"] == "centred"
    with pytest.raises(ConfigError):
        sources.parse_smoothing("future")


def test_kinds_and_location_rules(i80_path, commonroad_paths) -> None:
    i80 = sources.load_source(i80_path)
    assert i80.kind is sources.NGSIM and i80.label.startswith("NGSIM i-80 ")
    cr = sources.load_source(commonroad_paths[0])
    assert cr.kind is sources.COMMONROAD and cr.group == "commonroad"
    assert sources.short_scenes(cr.tracks) and not sources.short_scenes(i80.tracks)
    assert sources.source_group("i-80") == "i-80" and i80.group == "i-80"
    assert sources.kind_of_location("lankershim") is sources.NGSIM
    assert sources.kind_of_location("somewhere") is None
    syn = sources.load_source(None)
    assert syn.synthetic and syn.kind is sources.SYNTHETIC


def test_resolver_takes_names_files_and_directories(ngsim_dir, i80_path) -> None:
    by_name = sources.resolve_sources(["i80"], ngsim_dir)
    by_file = sources.resolve_sources([str(i80_path)])
    by_dir = sources.resolve_sources([str(ngsim_dir)])
    assert [s.label for s in by_name] == [s.label for s in by_file] == [s.label for s in by_dir]
    # the same recording twice is used once
    assert len(sources.resolve_sources(["i80", str(i80_path)], ngsim_dir)) == 1
    with pytest.raises(ConfigError, match="needs --data"):
        sources.resolve_sources(["i80"])
    with pytest.raises(DataError, match="source not found"):
        sources.resolve_sources(["/nonexistent/file.csv"])


def test_unknown_format_is_one_line(tmp_path) -> None:
    p = tmp_path / "traffic.parquet"
    p.write_bytes(b"PAR1")
    with pytest.raises(DataError, match="unknown source format"):
        sources.load_source(p)


def test_a_second_kind_of_a_name_is_refused() -> None:
    with pytest.raises(ConfigError, match="registered already"):
        sources.register_source_kind(sources.NGSIM)


def test_empty_data_directory_names_what_it_looked_for(tmp_path) -> None:
    """'all' finds nothing: the line names every data name looked for (it read "no all data")."""
    with pytest.raises(DataError) as every:
        sources.data_sources(tmp_path)
    assert str(every.value) == f"{tmp_path}: no i80 or commonroad data in the directory"
    with pytest.raises(DataError) as one:
        sources.data_sources(tmp_path, "commonroad")
    assert str(one.value) == f"{tmp_path}: no commonroad data in the directory"
