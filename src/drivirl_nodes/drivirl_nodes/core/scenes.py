"""Scene extraction: 5 s planning problems (ego log + neighbours) cut from a TrackSet.

Two modes (docs/method.md §4.2, §15):

* ``paper``: the reference's 50 evenly spaced starts over the ego's pass,
  ``linspace(10, len - 60, 50)`` (for 50 steps), so consecutive scenes overlap by ~80 %
  (method §4.2);
* ``clean``: back-to-back non-overlapping windows. A window holds ``steps + 1`` frames
  (frame0 .. frame0 + steps), so the stride is ``steps + 1``: no two scenes share a frame.

Neighbours of a scene are every other vehicle present at some frame of the window whose
longitudinal distance |x - ego_x| at that frame is <= ``neighbour_range_m`` (any lane, ramps
included; the paper says "within 50 metres"; the reference code used 50 ft, method §4.4). The set is
per scene, not per pass. Arrays are NaN where a neighbour is absent, with a presence mask.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .errors import DataError
from .traits import past_speed_mps, past_traits
from .types import HORIZON_STEPS, Scene, TrackSet

MODES = ("paper", "clean")
PAPER_LEAD_IN = 10     # reference: first start at index 10 of the pass
PAPER_TAIL = 10        # reference: last start at len - 60, i.e. 10 frames after the window


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown scene mode {mode!r} (expected one of {MODES})")


# id(TrackSet) -> (weak reference to it, its frame array, its _FrameIndex)
_INDEX_CACHE: dict[int, tuple[weakref.ref, np.ndarray, _FrameIndex]] = {}


@dataclass
class _FrameIndex:
    """Rows of a TrackSet sorted by frame, for window slicing."""

    order: np.ndarray
    frames: np.ndarray   # frame of each sorted row

    @classmethod
    def of(cls, tracks: TrackSet) -> _FrameIndex:
        """The index of ``tracks``, sorted once per TrackSet object: a full-period file has
        ~1.2 M rows, and re-sorting them for every driver cost more than the driver's scenes.
        Kept while the TrackSet lives and its ``frame`` array is the one indexed."""
        hit = _INDEX_CACHE.get(id(tracks))
        if hit is not None and hit[0]() is tracks and hit[1] is tracks.frame:
            return hit[2]
        order = np.argsort(tracks.frame, kind="stable")
        index = cls(order, tracks.frame[order])
        key = id(tracks)
        _INDEX_CACHE[key] = (weakref.ref(tracks, lambda _r: _INDEX_CACHE.pop(key, None)),
                             tracks.frame, index)
        return index

    def rows(self, f0: int, f1: int) -> np.ndarray:
        """Rows with f0 <= frame <= f1."""
        lo = np.searchsorted(self.frames, f0, side="left")
        hi = np.searchsorted(self.frames, f1, side="right")
        return self.order[lo:hi]


def _ego_rows(tracks: TrackSet, ego_id: int) -> np.ndarray:
    rows = tracks.rows_of(int(ego_id))
    if rows.shape[0] == 0:
        raise DataError(f"ego vehicle {ego_id} is not in the tracks of {tracks.location!r}",
                        path=tracks.source or None)
    return rows


def scene_starts(tracks: TrackSet, ego_id: int, mode: str = "paper", steps: int = HORIZON_STEPS,
                 n_paper: int = 50) -> np.ndarray:
    """Start frames of the ego's scenes (sorted, unique); every window is fully present."""
    _check_mode(mode)
    frames = tracks.frame[_ego_rows(tracks, ego_id)]
    n = frames.shape[0]
    if n < steps + 1:
        return np.zeros(0, np.int64)
    # index i is a valid start when rows i..i+steps are consecutive frames
    valid = frames[steps:] - frames[: n - steps] == steps
    if mode == "paper":
        length = n - 1                      # the reference's "length" (rows - 1)
        lo, hi = PAPER_LEAD_IN, length - (steps + PAPER_TAIL)
        if hi < lo:                         # short pass: clip to what the pass allows
            lo, hi = 0, n - 1 - steps
        idx = np.unique(np.linspace(lo, hi, n_paper).astype(np.int64))
        idx = idx[valid[idx]]
        return frames[idx]
    # clean: per contiguous run, back-to-back windows of steps + 1 frames
    new_run = np.ones(n, bool)
    new_run[1:] = frames[1:] != frames[:-1] + 1
    run_start = np.flatnonzero(new_run)
    run_len = np.diff(np.append(run_start, n))
    per_run = run_len // (steps + 1)
    base = np.repeat(run_start, per_run)
    k = np.arange(base.shape[0]) - np.repeat(np.cumsum(per_run) - per_run, per_run)
    return frames[base + k * (steps + 1)]


_STATE = ("x", "y", "vx", "vy", "ax", "ay")                 # checked finite in every window
_COLUMNS = (*_STATE, "lane", "length", "width")


def _nonfinite_at(cols: dict[str, np.ndarray], sel) -> int:
    """Position (in ``sel``) of the first row with a non-finite state value, else -1."""
    bad = ~np.isfinite(np.stack([cols[n][sel] for n in _STATE])).all(axis=0)
    return int(np.argmax(bad)) if bad.any() else -1


def _check_finite(tracks: TrackSet, rows: np.ndarray) -> None:
    i = _nonfinite_at({n: getattr(tracks, n) for n in _STATE}, rows)
    if i >= 0:
        _nan_error(tracks, int(tracks.vehicle_id[rows[i]]), int(tracks.frame[rows[i]]))


def _nan_error(tracks: TrackSet, vid: int, frame: int) -> None:
    raise DataError(f"NaN in the track of vehicle {vid} at frame {frame}",
                    path=tracks.source or None)


@dataclass
class _Span:
    """The rows of frames f0..f1 in frame order with their columns, gathered from the TrackSet
    once for all the windows of one ego pass: the windows are then contiguous slices (on a
    full-period file a window's ~7,000 rows were otherwise gathered column by column from
    1.2 M-row arrays for every scene)."""

    frame: np.ndarray
    vehicle_id: np.ndarray
    cols: dict[str, np.ndarray]

    @classmethod
    def of(cls, tracks: TrackSet, index: _FrameIndex, f0: int, f1: int) -> _Span:
        rows = index.rows(f0, f1)
        return cls(tracks.frame[rows], tracks.vehicle_id[rows],
                   {n: getattr(tracks, n)[rows] for n in _COLUMNS})

    def window(self, f0: int, f1: int) -> slice:
        """The span's rows with f0 <= frame <= f1."""
        return slice(int(np.searchsorted(self.frame, f0, side="left")),
                     int(np.searchsorted(self.frame, f1, side="right")))


def _build_scene(tracks: TrackSet, span: _Span, ego_rows: np.ndarray, ego_id: int,
                 frame0: int, steps: int, neighbour_range_m: float,
                 index: _FrameIndex | None = None) -> Scene:
    f1 = frame0 + steps
    ego_frames = tracks.frame[ego_rows]
    i0 = np.searchsorted(ego_frames, frame0)
    if i0 + steps >= ego_frames.shape[0] or ego_frames[i0] != frame0 \
            or ego_frames[i0 + steps] != f1:
        raise DataError(f"ego vehicle {ego_id} is not present at every frame "
                        f"{frame0}..{f1} of {tracks.location!r}", path=tracks.source or None)
    er = ego_rows[i0: i0 + steps + 1]
    _check_finite(tracks, er)
    ego_x = tracks.x[er]

    w = span.window(frame0, f1)
    sel = np.flatnonzero(span.vehicle_id[w] != ego_id) + w.start    # the others, frame order
    bad = _nonfinite_at(span.cols, sel)
    if bad >= 0:
        _nan_error(tracks, int(span.vehicle_id[sel[bad]]), int(span.frame[sel[bad]]))
    vid = span.vehicle_id[sel]
    k = span.frame[sel] - frame0
    near = np.abs(span.cols["x"][sel] - ego_x[k]) <= neighbour_range_m
    ids = np.unique(vid[near])
    keep = np.isin(vid, ids)
    sel, k = sel[keep], k[keep]
    slot = np.searchsorted(ids, vid[keep])
    shape = (ids.shape[0], steps + 1)

    def grid(name: str, fill, dtype) -> np.ndarray:
        out = np.full(shape, fill, dtype=dtype)
        out[slot, k] = span.cols[name][sel]
        return out

    present = np.zeros(shape, bool)
    present[slot, k] = True
    length = np.full(ids.shape[0], np.nan)
    width = np.full(ids.shape[0], np.nan)
    length[slot] = span.cols["length"][sel]
    width[slot] = span.cols["width"][sel]
    past = past_traits(tracks, ego_rows, int(i0), (index or _FrameIndex.of(tracks)).rows)
    return Scene(
        scene_id=f"{tracks.location}:{ego_id}:{frame0}", location=tracks.location,
        ego_id=int(ego_id), frame0=int(frame0), t0_s=tracks.t0_s + frame0 * tracks.dt_s,
        ego_length=float(np.median(tracks.length[er])),
        ego_width=float(np.median(tracks.width[er])),
        ego_x=ego_x.copy(), ego_y=tracks.y[er].copy(), ego_vx=tracks.vx[er].copy(),
        ego_vy=tracks.vy[er].copy(), ego_ax=tracks.ax[er].copy(), ego_ay=tracks.ay[er].copy(),
        ego_lane=tracks.lane[er].astype(int),
        neighbour_ids=ids.astype(np.int64),
        neighbour_x=grid("x", np.nan, float), neighbour_y=grid("y", np.nan, float),
        neighbour_vx=grid("vx", np.nan, float), neighbour_vy=grid("vy", np.nan, float),
        neighbour_present=present, neighbour_lane=grid("lane", 0, int),
        neighbour_length=length, neighbour_width=width, dt_s=tracks.dt_s,
        ego_past_speed_mps=past_speed_mps(tracks, ego_rows, int(i0)),
        ego_past_headway_s=past.headway_s, ego_past_following_s=past.following_s,
        ego_past_free_speed_mps=past.free_speed_mps, ego_past_free_s=past.free_s,
    )


def scene_at(tracks: TrackSet, ego_id: int, frame0: int, steps: int = HORIZON_STEPS,
             neighbour_range_m: float = 50.0) -> Scene:
    """The scene of ``ego_id`` starting at TrackSet frame ``frame0`` (ego present throughout).

    No road: the neighbour search is along the continuous road (longitudinal distance).
    """
    rows = _ego_rows(tracks, ego_id)
    index = _FrameIndex.of(tracks)
    span = _Span.of(tracks, index, int(frame0), int(frame0) + steps)
    return _build_scene(tracks, span, rows, int(ego_id), int(frame0), steps, neighbour_range_m,
                        index)


def extract_scenes(tracks: TrackSet, ego_id: int, *, mode: str = "paper",
                   steps: int = HORIZON_STEPS, n_paper: int = 50,
                   neighbour_range_m: float = 50.0) -> list[Scene]:
    """All scenes of one ego pass, in time order (``paper`` or ``clean`` starts, see module).

    Deterministic in both modes: randomness enters in ``split_scenes``.
    """
    starts = scene_starts(tracks, ego_id, mode, steps, n_paper)
    rows = _ego_rows(tracks, ego_id)
    if starts.shape[0] == 0:
        return []
    index = _FrameIndex.of(tracks)
    span = _Span.of(tracks, index, int(starts[0]), int(starts[-1]) + steps)
    return [_build_scene(tracks, span, rows, int(ego_id), int(f0), steps, neighbour_range_m,
                         index) for f0 in starts]


def _window(s: Scene) -> tuple[int, int, int]:
    return s.ego_id, s.frame0, s.frame0 + s.steps


def scenes_overlap(a: Scene, b: Scene) -> bool:
    """True when two scenes of the same ego share at least one frame."""
    ea, a0, a1 = _window(a)
    eb, b0, b1 = _window(b)
    return ea == eb and a0 <= b1 and b0 <= a1


def overlap_count(train: list[Scene], test: list[Scene]) -> int:
    """Number of test scenes that share a frame with some training scene (same ego)."""
    return sum(any(scenes_overlap(t, s) for s in train) for t in test)


def split_scenes(scenes: list[Scene], mode: str = "paper", n_train: int = 35,
                 seed: int = 0) -> tuple[list[Scene], list[Scene]]:
    """(train, test) split of one ego's scenes (or a pooled list), seeded.

    ``paper``: ``n_train`` scenes drawn at random without replacement, the rest for testing; with
    paper-mode scenes, test windows overlap training windows (method §4.2), see ``overlap_count``.
    ``clean``: a blocked split in time: one contiguous block of the time-ordered scenes (seeded
    position) is the test set, and any test scene that shares a frame with a training scene is
    dropped, so test windows are disjoint from every training window.
    With fewer than ``n_train + 1`` scenes, ``n_train`` becomes 70 % of them (at least 1 test).
    """
    _check_mode(mode)
    n = len(scenes)
    if n == 0:
        return [], []
    if n_train >= n:
        n_train = max(0, min(n - 1, int(round(0.7 * n))))
    rng = np.random.default_rng(seed)
    ordered = sorted(scenes, key=lambda s: (s.ego_id, s.frame0))
    if mode == "paper":
        pick = rng.permutation(n)
        train = sorted((ordered[i] for i in pick[:n_train]), key=lambda s: (s.ego_id, s.frame0))
        test = sorted((ordered[i] for i in pick[n_train:]), key=lambda s: (s.ego_id, s.frame0))
        return train, test
    n_test = n - n_train
    first = int(rng.integers(0, n - n_test + 1))
    test = ordered[first: first + n_test]
    train = ordered[:first] + ordered[first + n_test:]
    test = [t for t in test if not any(scenes_overlap(t, s) for s in train)]
    return train, test


def drivers_with_scenes(tracks: TrackSet, min_scenes: int,
                        mode: str = "paper", steps: int = HORIZON_STEPS,
                        n_paper: int = 50) -> list[int]:
    """Vehicle ids (passes) with at least ``min_scenes`` scenes in ``mode``, ascending."""
    _check_mode(mode)
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    out = []
    for vid in vids[counts >= steps + 1]:   # only vehicles long enough for one window
        if scene_starts(tracks, int(vid), mode, steps, n_paper).shape[0] >= min_scenes:
            out.append(int(vid))
    return out
