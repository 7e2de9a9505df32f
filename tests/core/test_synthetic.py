"""The embedded synthetic default traffic: determinism, NGSIM format round trip, plausibility."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.idm import neighbours_in_lanes
from drivirl_nodes.core.ngsim import STANDARD_COLUMNS, read_ngsim
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.tracks import clean_tracks, load_tracks

FT = 0.3048


@pytest.fixture(scope="module")
def traffic() -> tuple[pd.DataFrame, None]:
    """The default 180 s of seed 0 (its generation time: tests/bench/bench_forecasting.py)."""
    return synthetic.generate_traffic(seed=0, duration_s=180.0), None


@pytest.fixture(scope="module")
def written(traffic, tmp_path_factory):
    path = tmp_path_factory.mktemp("syn") / "us101_synthetic_seed0.txt"
    return synthetic.write_ngsim_txt(traffic[0], path)


def test_label_says_synthetic():
    assert "synthetic" in synthetic.SYNTHETIC_LABEL and "not NGSIM" in synthetic.SYNTHETIC_LABEL


def test_generation_size(traffic):
    df, _ = traffic
    assert df.Frame_ID.min() == 1 and df.Frame_ID.max() == 1800
    assert df.Vehicle_ID.nunique() > 300


def test_deterministic_per_seed(tmp_path):
    files = []
    for i, seed in enumerate((3, 3, 4)):
        df = synthetic.generate_traffic(seed=seed, duration_s=30.0)
        files.append(synthetic.write_ngsim_txt(df, tmp_path / f"run{i}.txt").read_bytes())
    assert files[0] == files[1]
    assert files[0] != files[2]


def test_default_source_is_cached(tmp_path):
    p = synthetic.default_source(cache_dir=tmp_path, seed=5, duration_s=20.0)
    assert p.exists() and p.parent == tmp_path and "seed5" in p.name
    stamp = p.stat().st_mtime_ns
    assert synthetic.default_source(cache_dir=tmp_path, seed=5, duration_s=20.0) == p
    assert p.stat().st_mtime_ns == stamp             # not regenerated
    assert synthetic.default_source(cache_dir=tmp_path, seed=6, duration_s=20.0) != p


def test_reads_back_as_ngsim(traffic, written):
    df, _ = traffic
    raw = read_ngsim(written, location="us-101")
    assert list(raw.columns[:18]) == list(STANDARD_COLUMNS) and len(raw.columns) == 19
    assert len(raw) == len(df)
    assert (raw.Global_Time.diff()[raw.Vehicle_ID.diff() == 0] == 100).all()
    assert raw.Global_Time.min() == synthetic.EPOCH_MS
    assert (raw.v_Class == 2).all()
    ts = clean_tracks(raw, "us-101", source=str(written), synthetic=True)
    assert ts.synthetic and ts.vehicle_ids().size >= 0.95 * df.Vehicle_ID.nunique()
    road = load_road("us-101")
    assert road.on_road(ts.x, ts.y).mean() > 0.999
    assert ts.vx.min() >= 0.0 and ts.vx.max() < 35.0
    assert np.quantile(np.abs(ts.vy), 0.999) < 2.5
    assert load_tracks(written, location="us-101").vehicle_ids().size == ts.vehicle_ids().size


def test_centres_round_trip_through_the_file(traffic, written):
    """The generator writes front centres; the reader's centres give back its bumper gaps:
    gap = Space_Headway - L_lead for every same-lane pair (off by (L_lead - L_ego)/2 if the
    reader kept the front as the centre)."""

    df, _ = traffic
    ts = clean_tracks(read_ngsim(written, location="us-101"), "us-101", smooth=False)
    frame0 = int(round((ts.t0_s * 1000 - synthetic.EPOCH_MS) / 100)) + 1
    got = pd.DataFrame({"Vehicle_ID": ts.vehicle_id, "Frame_ID": ts.frame + frame0,
                        "xc": ts.x, "yc": ts.y, "L": ts.length})
    both = df.merge(got, on=["Vehicle_ID", "Frame_ID"])
    assert len(both) > 0.95 * len(df)
    errs, checked = [], 0
    for f in both.Frame_ID.unique()[::60]:
        fr = both[both.Frame_ID == f].reset_index(drop=True)
        nb = neighbours_in_lanes(fr.xc.to_numpy(), fr.yc.to_numpy(), fr.L.to_numpy(),
                                 fr.yc.to_numpy(), 0.5)        # narrow band: same lane, settled
        has = nb.leader_idx >= 0
        lead_id = fr.Vehicle_ID.to_numpy()[nb.leader_idx[has]]
        ok = fr.Preceding.to_numpy()[has] == lead_id
        true_gap = (fr.Space_Headway.to_numpy() * FT - fr.L.to_numpy()[nb.leader_idx])[has]
        errs.append(np.abs(nb.lead_gap[has] - true_gap)[ok])
        checked += int(ok.sum())
    err = np.concatenate(errs)
    assert checked > 1000
    assert np.quantile(err, 0.99) < 0.02 and err.max() < 0.1          # m


def test_no_collisions_same_lane(traffic):
    df, _ = traffic
    d = df.sort_values(["Frame_ID", "Lane_ID", "Local_Y"])
    f, lane = d.Frame_ID.to_numpy(), d.Lane_ID.to_numpy()
    front, length = d.Local_Y.to_numpy() * FT, d.v_Length.to_numpy() * FT
    same = (f[1:] == f[:-1]) & (lane[1:] == lane[:-1])
    gap = (front[1:] - length[1:]) - front[:-1]         # leader's rear minus follower's front
    assert same.sum() > 50_000
    assert gap[same].min() > 0.0


def test_neighbour_columns_consistent(traffic):
    df, _ = traffic
    key = df.set_index(["Frame_ID", "Vehicle_ID"])
    rows = df[df.Preceding > 0].sample(2000, random_state=0)
    lead = key.loc[list(zip(rows.Frame_ID, rows.Preceding))]
    assert (lead.Lane_ID.to_numpy() == rows.Lane_ID.to_numpy()).all()
    sh = lead.Local_Y.to_numpy() - rows.Local_Y.to_numpy()
    assert (sh > 0).all() and np.allclose(sh, rows.Space_Headway.to_numpy(), atol=1e-6)
    assert np.allclose(rows.Time_Headway, rows.Space_Headway / rows.v_Vel, rtol=1e-9)
    fol = df[df.Following > 0].sample(2000, random_state=1)
    back = key.loc[list(zip(fol.Frame_ID, fol.Following))]
    assert (back.Preceding.to_numpy() == fol.Vehicle_ID.to_numpy()).all()
    assert (df.loc[df.Preceding == 0, "Space_Headway"] == 0).all()


def test_lane_changes_lanes_speeds(traffic):
    df, _ = traffic
    assert df.attrs["lane_changes"] >= 20
    changes = (df.groupby("Vehicle_ID").Lane_ID.nunique() > 1).sum()
    assert changes >= 20
    assert set(df.Lane_ID.unique()) == {1, 2, 3, 4, 5, 6}
    assert df.Lane_ID.value_counts().min() > 1000
    aux = df[df.Lane_ID == 6].Local_Y * FT
    assert aux.min() > 165.0 and aux.max() < 440.0       # the auxiliary lane exists there only
    v = df.v_Vel * FT
    assert v.min() >= 0.0 and v.max() < 35.0 and 10.0 < v.mean() < 30.0
    # varied drivers: per-vehicle typical speeds spread out
    assert (df.groupby("Vehicle_ID").v_Vel.median() * FT).std() > 1.0
    # lane changes are gradual: lateral speed stays small, no lateral jumps
    d = df.sort_values(["Vehicle_ID", "Frame_ID"])
    same = d.Vehicle_ID.diff().to_numpy() == 0
    lat = np.abs(d.Local_X.diff().to_numpy()[same]) * FT / 0.1
    assert lat.max() < 2.5 and (lat > 0.3).sum() > 500
