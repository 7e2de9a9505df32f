"""Box headings of logged vehicles in the closed loop (``core.body_heading``) by hand: a long
vehicle whose logged position weaves keeps its body along its path; a car changing lanes
points where it goes; a vehicle that stopped keeps the heading it arrived with."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivirl_nodes.core.body_heading import body_heading, with_body_heading
from tests.core.test_closed_loop import DT, tracks_of


def _with_path(tracks, vid, y, length_m):
    """``tracks`` with vehicle ``vid``'s y (and vy from it) and length replaced."""
    r = tracks.rows_of(vid)
    ty, tvy, tl = tracks.y.copy(), tracks.vy.copy(), tracks.length.copy()
    ty[r], tvy[r], tl[r] = y, np.gradient(y, DT), length_m
    return replace(tracks, y=ty, vy=tvy, length=tl)


def test_a_weaving_bus_keeps_its_body_along_its_path():
    """A 20.6 m bus at 5 m/s whose logged y weaves +-0.5 m with a 2 s period (the velocity's
    direction swings +-9 deg, as bus 86 of the shared I-80 pass did): its body stays within
    2 deg of the road, its front corner within 0.4 m of where the straight bus has it."""
    n = 200
    t = np.arange(n) * DT
    tr = _with_path(tracks_of({1: (5.0 * t, -8.0)}, n), 1, -8.0 + 0.5 * np.sin(np.pi * t), 20.6)
    v_heading = np.degrees(np.arctan2(tr.vy, tr.vx))
    h = np.degrees(body_heading(tr))
    assert np.abs(v_heading).max() > 8.0
    assert np.abs(h[45:]).max() < 2.0          # once it has driven its own length
    assert 10.3 * np.sin(np.radians(np.abs(h[45:]).max())) < 0.4


def test_a_lane_change_points_where_the_car_goes():
    """A 4.5 m car at 15 m/s moving 3.66 m sideways over 4 s: after its first length its body
    heading is the velocity's within 1.5 deg (a chord over 0.3 s)."""
    n = 120
    t = np.arange(n) * DT
    y = -3.66 * np.clip((t - 2.0) / 4.0, 0.0, 1.0) ** 2 * (3 - 2 * np.clip((t - 2.0) / 4.0, 0, 1))
    tr = _with_path(tracks_of({1: (15.0 * t, 0.0)}, n), 1, y, 4.5)
    v_heading = np.degrees(np.arctan2(tr.vy, tr.vx))
    h = np.degrees(body_heading(tr))
    assert np.abs(h[5:] - v_heading[5:]).max() < 1.5
    assert np.degrees(np.abs(np.arctan2(tr.vy, tr.vx))).max() > 3.0   # it did change lanes


def test_a_stopped_car_keeps_its_arrival_heading_and_its_speed():
    """A car that drives 30 m along the road and stands, with a velocity of 1e-3 m/s pointing
    across the road (the noise of a standing NGSIM vehicle): its body stays along the road (its
    chord); a car logged standing from its first row points along the road (the reader's
    faded velocity direction); speeds are kept."""
    n = 100
    x = np.minimum(np.arange(n) * DT * 10.0, 30.0)
    tr = tracks_of({1: (x, 0.0), 2: (np.full(n, 50.0), -3.66)}, n)
    still = tr.vx < 1e-6
    vx, vy = tr.vx.copy(), tr.vy.copy()
    vx[still], vy[still] = 0.0, 1e-3
    tr = replace(tr, vx=vx, vy=vy)
    h = body_heading(tr)
    assert np.abs(h).max() < 1e-3              # the standing one's 90 deg noise faded out
    out = with_body_heading(tr)
    assert np.allclose(np.hypot(out.vx, out.vy), np.hypot(tr.vx, tr.vy))
    assert np.abs(out.vy).max() < 1e-5
