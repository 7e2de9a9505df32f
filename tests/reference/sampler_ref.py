"""Reference candidate sampler: the straightforward form of ``core/sampler.py``, for equivalence.

``sample_candidates(..., human=True)`` of the compiled-cycle sampler must give every Candidates
field bit for bit equal to ``concat(sample(...), human(...))`` here. The lane rules are written
out as Python loops over ``road.lanes`` (not ``Road.lane_neighbours``), the targets with plain
lists; the polynomial closed form is the one compiled kernel
(``polynomial_kernels.candidate_polynomials``, candidates independent of each other), called once
per candidate set as the former sampler did.
"""
from __future__ import annotations

import math

import numpy as np

from drivirl_nodes.core import polynomial_kernels
from drivirl_nodes.core.road import DRIVABLE_KINDS, Road
from drivirl_nodes.core.sampler import LATERAL_ORDER, Candidates, SamplingConfig
from drivirl_nodes.core.types import Scene


def nearest_lane(road: Road, x: float, y: float, drivable_only: bool) -> int:
    """Index of the nearest lane (|y - centre|, ties: the first) whose x range holds x; -1."""
    best, q_best = math.inf, -1
    for q, ln in enumerate(road.lanes):
        if (ln.kind in DRIVABLE_KINDS or not drivable_only) and ln.x_start_m <= x <= ln.x_end_m:
            d = abs(y - ln.y_centre_m)
            if d < best:
                best, q_best = d, q
    return q_best


def side_centre(road: Road, x: float, own: int, sign: float) -> float:
    """Centre of the drivable lane one own-lane width (within 25 %) to side ``sign``; NaN."""
    if own < 0:
        return math.nan
    c_own, w_own = road.lanes[own].y_centre_m, road.lanes[own].width_m
    best, found = math.inf, math.nan
    for ln in road.lanes:
        if ln.kind in DRIVABLE_KINDS and ln.x_start_m <= x <= ln.x_end_m:
            off = abs(ln.y_centre_m - c_own - sign * w_own)
            if off <= 0.25 * w_own and off < best:
                best, found = off, ln.y_centre_m
    return found


def target_speeds(v0: float, config: SamplingConfig) -> list[float]:
    if config.paper_code_speeds:
        return np.linspace(max(v0 - 5.0, 0.0), v0 + 5.0, config.n_paper_speeds).tolist()
    v = [max(v0 + float(o), 0.0) for o in config.speed_offsets_mps]
    return sorted(set(v)) if config.dedupe_speeds else sorted(v)


def lateral_targets(scene: Scene, road: Road, config: SamplingConfig
                    ) -> tuple[list[float], list[int]]:
    x0, y0 = float(scene.ego_x[0]), float(scene.ego_y[0])
    own = nearest_lane(road, x0, y0, drivable_only=True)
    left, right = side_centre(road, x0, own, 1.0), side_centre(road, x0, own, -1.0)
    if config.all_lateral:        # a missing side: own centre +/- own width (reference: off-road)
        idx = nearest_lane(road, x0, y0, drivable_only=False)
        if idx >= 0:
            centre, width = road.lanes[idx].y_centre_m, road.lanes[idx].width_m
        else:
            centre, width = y0, float(np.median([ln.width_m for ln in road.lanes]))
        if math.isnan(left):
            left = centre + width
        if math.isnan(right):
            right = centre - width
    kept = [(d, yy) for d, yy in zip(LATERAL_ORDER, (left, y0, right)) if not math.isnan(yy)]
    return [yy for _, yy in kept], [d for d, _ in kept]


def build(scene: Scene, target_vx: list, target_y: list, lateral: list, config: SamplingConfig,
          is_human: bool) -> Candidates:
    t = np.arange(config.steps + 1) * config.dt_s
    M = len(target_vx)
    tv, ty = np.array(target_vx, dtype=np.float64), np.array(target_y, dtype=np.float64)
    start = np.array([scene.ego_x[0], scene.ego_vx[0], scene.ego_ax[0], scene.ego_y[0],
                      scene.ego_vy[0], scene.ego_ay[0]], dtype=np.float64)
    ends = np.array([config.axe_mps2, config.vye_mps, config.aye_mps2], dtype=np.float64)
    cx, cy = np.empty((M, 5)), np.empty((M, 6))
    px, py = np.empty((3, M, t.size)), np.empty((3, M, t.size))
    polynomial_kernels.candidate_polynomials(start, ends, float(config.horizon_s), tv, ty, t, cx,
                                             cy, px, py)
    return Candidates(target_vx=tv, target_y=ty, lateral=np.array(lateral, dtype=np.int8), t=t,
                      x=px[0], y=py[0], vx=px[1], vy=py[1], ax=px[2], ay=py[2], coeff_x=cx,
                      coeff_y=cy, is_human=np.full(M, is_human))


def sample_candidates(scene: Scene, road: Road, config: SamplingConfig,
                      rng: np.random.Generator | None = None) -> Candidates:
    """The sampled candidates, lateral-major (left, keep, right), speeds ascending."""
    if rng is None and config.lateral_noise_std_m > 0:
        rng = np.random.default_rng(config.seed)
    speeds = target_speeds(float(scene.ego_vx[0]), config)
    ys, decs = lateral_targets(scene, road, config)
    tv = [v for _ in ys for v in speeds]
    ty = [y for y in ys for _ in speeds]
    lat = [d for d in decs for _ in speeds]
    if config.lateral_noise_std_m > 0:
        ty = (np.array(ty) + rng.normal(0.0, config.lateral_noise_std_m, size=len(ty))).tolist()
    return build(scene, tv, ty, lat, config, is_human=False)


def human_candidate(scene: Scene, config: SamplingConfig) -> Candidates:
    """The demonstration's polynomial to the logged end at min(T, scene) (M = 1): the logged
    end speed (paper code), or the target speed that puts the quartic on the logged end x."""
    k = min(config.steps, scene.steps)
    ye, y0 = float(scene.ego_y[k]), float(scene.ego_y[0])
    if config.human_end == "speed" or k == 0:
        vxe = float(scene.ego_vx[k])
    else:   # x(t) = x0 + v0 t + a0 t^2/2 + dv B(t) + da C(t), solved for dv
        T, t = float(config.horizon_s), k * float(config.dt_s)
        x0, v0, a0 = float(scene.ego_x[0]), float(scene.ego_vx[0]), float(scene.ego_ax[0])
        da = float(config.axe_mps2) - a0
        B = t ** 3 / (T * T) - t ** 4 / (2 * T ** 3)
        C = t ** 4 / (4 * T * T) - t ** 3 / (3 * T)
        vxe = v0 + a0 * T + (float(scene.ego_x[k]) - x0 - v0 * t - a0 * t * t / 2 - da * C) / B
    dec = 0 if abs(ye - y0) < 1.0 else (1 if ye > y0 else -1)
    return build(scene, [vxe], [ye], [dec], config, is_human=True)


def scene_candidates(scene: Scene, road: Road, config: SamplingConfig,
                     rng: np.random.Generator | None = None) -> Candidates:
    """Sampled + human (last): every field concatenated."""
    a, b = sample_candidates(scene, road, config, rng), human_candidate(scene, config)
    names = ("target_vx", "target_y", "lateral", "x", "y", "vx", "vy", "ax", "ay", "coeff_x",
             "coeff_y", "is_human")
    return Candidates(t=a.t, **{n: np.concatenate((getattr(a, n), getattr(b, n)))
                                for n in names})
