"""The online adapter, without ROS: snapshots fed one by one (the road arriving late) give the
versions the offline computation over the whole record gives; a population file round-trips and
a bad one is refused with one line."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import feature_registry as fr
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import DRIVING_FEATURE_NAMES, FEATURE_NAMES
from drivirl_nodes.core.population import DriverTypes
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.io.bagio import tracks_from_snapshots
from drivirl_nodes.pipeline import online_adapt
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.sources import load_source, select

SCALES = np.array([300.0, 50.0, 10.0, 200.0, 20.0, 20.0, 1.0, 20.0])
TYPES = np.array([[0.2, -1.0, -2.0, -0.5, -3.0, -1.0, -10.0, -1.0],
                  [2.0, -0.2, -1.0, -2.0, -0.5, -0.2, -10.0, -0.3]])


def test_population_file_round_trip_and_refusal(tmp_path):
    model = DriverTypes(TYPES, np.log([0.3, 0.7]), FEATURE_NAMES, SCALES)
    p = online_adapt.save_population(model, 0.5, tmp_path / "p.yaml")
    back, lam = online_adapt.load_population(p)
    assert lam == 0.5 and back.feature_names == FEATURE_NAMES
    np.testing.assert_array_equal(back.theta, TYPES)
    np.testing.assert_array_equal(back.log_pi, model.log_pi)
    bad = tmp_path / "bad.yaml"
    bad.write_text(p.read_text().replace("forgetting: 0.5", "forgetting: 1.5"))
    with pytest.raises(ConfigError, match="forgetting"):
        online_adapt.load_population(bad)
    with pytest.raises(ConfigError, match="not a population file"):
        online_adapt.load_population(tmp_path / "missing.yaml")
    # the general model (the online curve's reference) round-trips; old files have none
    assert online_adapt.load_general(p) is None
    g = online_adapt.save_population(model, 0.5, tmp_path / "g.yaml", general=TYPES[1])
    np.testing.assert_array_equal(online_adapt.load_general(g).weights, TYPES[1])
    nan = tmp_path / "nan.yaml"
    head, _, tail = g.read_text().rpartition("- -0.3\n")       # the general's last weight
    nan.write_text(head + "- .nan\n" + tail)
    assert nan.read_text() != g.read_text()
    with pytest.raises(ConfigError, match="general weights must be finite"):
        online_adapt.load_general(nan)
    # the population's features say the variant its windows are built with
    assert online_adapt.population_variant(model) == "proposed"
    ext = DriverTypes(np.zeros((1, len(DRIVING_FEATURE_NAMES))), np.zeros(1),
                      DRIVING_FEATURE_NAMES, np.ones(len(DRIVING_FEATURE_NAMES)))
    assert online_adapt.population_variant(ext) == "extended"
    odd = DriverTypes(TYPES[:, :3], np.log([0.3, 0.7]), FEATURE_NAMES[:3], SCALES[:3])
    with pytest.raises(ConfigError, match="no protocol variant"):
        online_adapt.population_variant(odd)


def test_population_variant_sees_a_registered_variant():
    """The variant a population's features name comes from the feature registry: a toy
    variant registered from a test module is found, and is gone once unregistered."""
    names = (*FEATURE_NAMES, "toy_abs_y")
    toy = DriverTypes(np.zeros((1, len(names))), np.zeros(1), names, np.ones(len(names)))
    fr.register_feature(fr.FeatureSpec("toy_abs_y", "|y| (>= 0)", "m",
                                       step_values=lambda cols, ctx: np.abs(cols.y_m),
                                       variants=frozenset({"toy_set"})))
    try:
        assert online_adapt.population_variant(toy) == "toy_set"
        eight = DriverTypes(TYPES, np.log([0.3, 0.7]), FEATURE_NAMES, SCALES)
        assert online_adapt.population_variant(eight) == "proposed"
    finally:
        fr.unregister_feature("toy_abs_y")
    with pytest.raises(ConfigError, match="no protocol variant"):
        online_adapt.population_variant(toy)


def test_streamed_versions_equal_offline(i80_path):
    src = load_source(i80_path)
    tracks = select(src.tracks, duration_s=20.0)
    snaps = cv.snapshots_from_tracks(tracks)
    record = tracks_from_snapshots(snaps)
    ego = next(int(v) for v in record.vehicle_ids()
               if P.scene_starts(record, int(v), "clean").shape[0] >= 2)
    model = DriverTypes(TYPES, np.log([0.5, 0.5]), FEATURE_NAMES, SCALES)
    cfg = PC.ProtocolConfig.clean()
    ad = online_adapt.OnlineAdapter(ego, model, 0.7, cfg)
    live = [ad.prior()]
    for i, s in enumerate(snaps):
        if i == 60:
            ad.road = src.road                 # the road arrives 6 s late: windows wait
        live += ad.add(s)
    off = online_adapt.offline_versions(record, src.road, ego, model, 0.7, cfg)
    assert len(off) >= 3 and [v.version for v in live] == [v.version for v in off]
    for a, b in zip(live, off):
        np.testing.assert_allclose(a.weights.weights, b.weights.weights, rtol=0, atol=1e-12)
        assert (a.windows, a.valid, a.frame) == (b.windows, b.valid, b.frame)
