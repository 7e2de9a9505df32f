"""The planner's scheduler without a ROS graph: real I-80 snapshots, fed by hand and by a
thread."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivirl_nodes.core import scenes
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import sources
from drivirl_nodes.pipeline.scheduler import (
    Cycle,
    EnvironmentSource,
    EventKind,
    PlanningScheduler,
    SchedulerConfig,
)

PERIOD = 10      # frames (1 s)
STEPS = 50       # 5 s horizon
LOG, FC = EnvironmentSource.LOG_REPLAY, EnvironmentSource.FORECAST


@pytest.fixture(scope="module")
def src(i80_path):
    return sources.load_source(i80_path)


@pytest.fixture(scope="module")
def snaps(src):
    return cv.snapshots_from_tracks(src.tracks)


@pytest.fixture(scope="module")
def ego(src):
    """A vehicle present in every frame of the first 50 s."""
    t = src.tracks
    for vid in t.vehicle_ids():
        f = t.frame[t.rows_of(int(vid))]
        if f[0] == t.frame.min() and len(f) >= 500 and np.all(np.diff(f[:500]) == 1):
            return int(vid)
    raise AssertionError("no long track from the first frame")


def make(mode, egos, road, **kw) -> PlanningScheduler:
    cfg = SchedulerConfig(mode, PERIOD, STEPS, kw.pop("deadline_s", 1.0), **kw)
    return PlanningScheduler(cfg, egos, road)


def feed(sched, snaps, n, t_wall=0.0):
    for s in snaps[:n]:
        assert sched.add_snapshot(s, t_wall) is None


def test_config_is_validated():
    with pytest.raises(ValueError, match="EnvironmentSource"):
        SchedulerConfig("log_replay", PERIOD, STEPS, 1.0)
    with pytest.raises(ValueError, match=">= 1"):
        SchedulerConfig(LOG, 0, STEPS, 1.0)
    with pytest.raises(ValueError, match="deadline_s"):
        SchedulerConfig(LOG, PERIOD, STEPS, float("nan"))
    assert SchedulerConfig(LOG, PERIOD, STEPS, 1.0).keep_frames >= STEPS + PERIOD


def test_log_replay_cycle_ready_when_its_scene_has_arrived(src, snaps, ego):
    sched = make(LOG, [ego], src.road)
    f0 = int(snaps[0].frame)
    assert f0 % PERIOD == 0
    feed(sched, snaps, STEPS)                 # frames f0 .. f0+49: the scene is one short
    step = sched.step(1.0)
    assert step.ready == [] and step.events == []
    assert sched.add_snapshot(snaps[STEPS], 2.0) is None
    (c,) = sched.step(3.0).ready
    assert (c.ego, c.frame0, c.t0_s) == (ego, f0, snaps[0].t_s)
    assert c.trigger_t_s == snaps[STEPS].t_s and c.trigger_wall_s == 2.0
    offline = scenes.scene_at(src.tracks, ego, f0, STEPS, 50.0)
    online_scene = scenes.scene_at(c.tracks, ego, f0, STEPS, 50.0)
    assert np.array_equal(offline.ego_x, online_scene.ego_x)
    assert np.array_equal(offline.neighbour_ids, online_scene.neighbour_ids)
    assert sched.step(4.0).ready == []        # planned once


def test_deadline_is_sim_time_after_ready(src, snaps, ego):
    sched = make(LOG, [ego], src.road, deadline_s=1.0)
    feed(sched, snaps, STEPS + 1)
    (c,) = sched.step(0.0).ready
    assert sched.deadline_missed(c) == (False, snaps[STEPS].t_s)
    feed(sched, snaps[STEPS + 1:], PERIOD)    # sim time advances by exactly the deadline
    late, now = sched.deadline_missed(c)
    assert late and now == pytest.approx(c.trigger_t_s + 1.0)
    assert sched.egos[ego].plans == 2


def test_forecast_cycle_waits_for_its_forecast_then_drops(src, snaps, ego):
    sched = make(FC, [ego], src.road)
    feed(sched, snaps, 1)
    assert sched.step(0.0).ready == []
    sched.add_forecast(ego, cv.ns_from_seconds(snaps[0].t_s) + 1, {"id": []})   # another stamp
    assert sched.step(0.0).ready == []
    sched.add_forecast(ego, cv.ns_from_seconds(snaps[0].t_s), {"id": [7]})
    (c,) = sched.step(0.0).ready
    assert c.forecast == {"id": [7]} and c.snapshot is snaps[0] and c.trigger_t_s == c.t0_s
    # the next cycle gets no forecast: dropped (a deadline miss) once its grace has passed
    grace = sched.config.forecast_grace_frames
    feed(sched, snaps[1:], PERIOD + grace)
    kinds = [e.kind for e in sched.step(0.0).events]
    assert kinds == []                        # cycle at frame PERIOD is still within its grace
    assert sched.add_snapshot(snaps[PERIOD + grace + 1], 0.0) is None
    ev = [e for e in sched.step(0.0).events if e.kind is EventKind.CYCLE_NO_FORECAST]
    assert [e.frame for e in ev] == [int(snaps[PERIOD].frame)] and ev[0].miss


def test_ego_leaving_the_section_and_absent_ego(src, snaps, ego):
    """Every track of the 60 s file runs to its end, so the section is cut at the ego's median x:
    the ego leaves once, at its first frame beyond it; an absent ego is warned about, throttled."""
    t = src.tracks
    r = t.rows_of(ego)
    x_max = float(np.median(t.x[r]))
    first_out = int(t.frame[r][np.flatnonzero(t.x[r] > x_max)[0]])
    absent = 424242
    sched = make(LOG, [ego, absent], src.road, section_x_max_m=x_max)
    events, cycles = [], []
    for s in snaps[:400]:
        sched.add_snapshot(s, 0.0)
        step = sched.step(0.0)
        events += step.events
        cycles += step.ready
    left = [e for e in events if e.kind is EventKind.EGO_LEFT]
    waiting = [e for e in events if e.kind is EventKind.EGO_WAITING]
    assert [(e.ego, e.frame) for e in left] == [(ego, first_out)] and sched.egos[ego].done
    assert cycles and all(c.frame0 < first_out for c in cycles)
    assert {e.ego for e in waiting} == {absent} and not sched.egos[absent].seen
    gaps = np.diff([e.t_s for e in waiting])   # one warning per 10 s of sim time
    assert len(waiting) >= 2 and np.all(gaps >= 10.0 - 1e-9)


def test_cycles_evicted_before_planning_are_counted(src, snaps, ego):
    """A planning thread that falls behind the buffer loses no cycle silently."""
    sched = make(LOG, [ego], src.road)
    n = 2 * sched.config.keep_frames
    feed(sched, snaps, n)
    step = sched.step(0.0)
    evicted = [e.frame for e in step.events if e.kind is EventKind.CYCLE_EVICTED]
    ready = [c.frame0 for c in step.ready]
    opened = [int(s.frame) for s in snaps[:n] if int(s.frame) % PERIOD == 0]
    latest = int(snaps[n - 1].frame)
    assert evicted and all(f < latest - sched.config.keep_frames for f in evicted)
    assert sorted(evicted + ready) == [f for f in opened if f + STEPS <= latest]


def test_skip_late_keeps_the_newest_cycle(src, snaps, ego):
    sched = make(LOG, [ego], src.road, skip_late=True)
    feed(sched, snaps, STEPS + 2 * PERIOD + 1)     # three cycles ready at once
    step = sched.step(0.0)
    assert [c.frame0 for c in step.ready] == [int(snaps[2 * PERIOD].frame)]
    skipped = [e for e in step.events if e.kind is EventKind.CYCLE_SKIPPED_LATE]
    assert len(skipped) == 2 and all(e.miss for e in skipped)


def test_stale_and_duplicate_snapshots_are_refused_and_counted(src, snaps, ego):
    sched = make(LOG, [ego], src.road)
    feed(sched, snaps, 5)
    assert "duplicate" in sched.add_snapshot(snaps[4], 0.0)
    assert "stale" in sched.add_snapshot(snaps[2], 0.0)
    assert sched.stale_snapshots == 2


def test_no_road_waits(snaps, ego):
    sched = make(LOG, [ego], None)
    feed(sched, snaps, STEPS + 1)
    step = sched.step(0.0)
    assert step.ready == [] and [e.kind for e in step.events] == [EventKind.NO_ROAD]


def test_arrived_futures_carry_the_logged_ego(src, snaps, ego):
    sched = make(FC, [ego], src.road)
    feed(sched, snaps, 1)
    sched.add_forecast(ego, cv.ns_from_seconds(snaps[0].t_s), {})
    (c,) = sched.step(0.0).ready
    scene = scenes.scene_at(src.tracks, ego, c.frame0, STEPS, 50.0)
    sched.await_future(c, "plan", scene)
    feed(sched, snaps[1:], STEPS - 1)
    assert sched.arrived_futures() == ([], [])
    sched.add_snapshot(snaps[STEPS], 0.0)
    (done,), events = sched.arrived_futures()
    assert events == [] and done[0] is c and done[1] == "plan"
    assert np.allclose(done[2].ego_x, scene.ego_x) and np.allclose(done[2].ego_vx, scene.ego_vx)


def test_concurrent_receive_and_step(src, snaps, ego):
    """A receiving thread and the planning loop at once: every cycle becomes ready exactly once."""
    n = 400
    sched = make(LOG, [ego], src.road)
    errors = []

    def receive():
        try:
            for s in snaps[:n]:
                sched.add_snapshot(s, time.monotonic())
        except Exception as exc:  # reported below: a failure in the thread must fail the test
            errors.append(exc)

    th = threading.Thread(target=receive)
    th.start()
    ready, evicted = [], []
    t_end = time.monotonic() + 60.0
    while th.is_alive() and time.monotonic() < t_end:
        step = sched.step(time.monotonic())
        ready += [c.frame0 for c in step.ready]
        evicted += [e.frame for e in step.events if e.kind is EventKind.CYCLE_EVICTED]
    th.join(timeout=10.0)
    step = sched.step(time.monotonic())
    ready += [c.frame0 for c in step.ready]
    evicted += [e.frame for e in step.events if e.kind is EventKind.CYCLE_EVICTED]
    assert not errors and not th.is_alive()
    latest = int(snaps[n - 1].frame)
    want = [int(s.frame) for s in snaps[:n] if int(s.frame) % PERIOD == 0
            and int(s.frame) + STEPS <= latest]
    assert sorted(ready + evicted) == want and len(set(ready)) == len(ready)
    print(f"{len(ready)} cycles ready, {len(evicted)} evicted (planning behind)")


def test_has_ready_and_the_publish_time_of_the_trigger(src, snaps, ego):
    """has_ready() says what step() is about to return (the planner defers its markers then);
    a cycle carries when its trigger snapshot was published (the end-to-end latency's start)."""
    sched = make(FC, [ego], src.road)
    assert sched.add_snapshot(snaps[0], 5.0, 1.7e9) is None
    assert not sched.has_ready()
    sched.add_forecast(ego, cv.ns_from_seconds(snaps[0].t_s), {"id": [7]})
    assert sched.has_ready()
    (c,) = sched.step(6.0).ready
    assert not sched.has_ready()
    times = (c.rx_wall_s, c.sent_unix_s, c.trigger_wall_s, c.trigger_sent_unix_s)
    assert times == (5.0, 1.7e9, 5.0, 1.7e9)
    log = make(LOG, [ego], src.road)
    for k, s in enumerate(snaps[:STEPS]):
        assert log.add_snapshot(s, float(k), 1.7e9 + k) is None
    assert not log.has_ready()
    assert log.add_snapshot(snaps[STEPS], 99.0, 2.0e9) is None   # completes the first scene
    assert log.has_ready()
    (c,) = log.step(100.0).ready
    assert (c.trigger_wall_s, c.trigger_sent_unix_s) == (99.0, 2.0e9) and not log.has_ready()


def test_a_cycle_waits_for_the_stamp_the_forecaster_publishes():
    """The forecaster stamps its forecast with conversions.stamp_from_seconds(t0); the cycle's
    key must be that stamp's nanoseconds for every epoch time (a key rounded its own way made
    every forecast-mode cycle miss its forecast once stamps became whole microseconds)."""
    for t0 in 1113433136.6 + 0.1 * np.arange(600):
        c = Cycle(ego=1, frame0=0, t0_s=float(t0), rx_wall_s=0.0)
        assert c.t0_ns == cv.stamp_ns(cv.stamp_from_seconds(float(t0)))
