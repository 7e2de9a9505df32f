"""Reference (test-only) single-driver protocol path: split, buffers, filter, fit, evaluate,
written out step by step to cross-check ``protocol.run_protocol``'s rows."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline.protocol import driver_split, evaluate, fit_personalized
from drivirl_nodes.pipeline.protocol_buffers import build_buffer, valid_demos
from drivirl_nodes.pipeline.protocol_config import ProtocolConfig, driver_key


@dataclass
class DriverResult:
    """One driver's personalized fit for one variant."""

    driver_id: str
    weights: RewardWeights | None
    history: dict
    train_metrics: dict
    test_metrics: dict
    n_train: int
    n_test: int
    n_dropped: int
    variant: str = "proposed"
    train_buffer: FeatureBuffer | None = None   # after the validity filter
    test_buffer: FeatureBuffer | None = None


def fit_driver(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig,
               variant: str = "proposed", cache_dir: str | Path | None = None) -> DriverResult:
    """Split, build buffers, filter the training demos, fit and evaluate one driver."""
    key = driver_key(tracks, ego_id)
    train, test = driver_split(tracks, road, ego_id, config)
    tr = build_buffer(train, road, config, variant, cache_dir=cache_dir)
    te = build_buffer(test, road, config, variant, cache_dir=cache_dir)
    ok = valid_demos(tr, config)
    tr_kept = tr.select(ok)
    w, hist = fit_personalized(tr_kept, config, key)
    empty = {"n_scenes": 0}
    return DriverResult(key, w, hist,
                        evaluate(w, tr_kept, config.hl_k) if w is not None else empty,
                        evaluate(w, te, config.hl_k) if w is not None else empty,
                        int(ok.sum()), len(test), int((~ok).sum()), variant, tr_kept, te)


