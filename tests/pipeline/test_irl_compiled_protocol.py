"""The compiled max-ent fits and scores equal the NumPy reference on the protocol's own buffers
of real I-80 drivers (the buffers come from the pipeline, hence this test lives here)."""
from __future__ import annotations

from drivirl_nodes.core.irl import fit_maxent
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC
from tests.core.test_irl_compiled import _assert_same, _assert_same_scores


def test_compiled_adam_equals_reference_on_real_i80_buffers(i80_path) -> None:
    tracks = load_tracks(i80_path)
    road = load_road(tracks.location)
    config = PC.ProtocolConfig.paper()
    ev, _ = P.eligible_drivers([(tracks, road)], config)
    for _si, vid in ev[:2]:
        train, _test = P.driver_split(tracks, road, vid, config)
        for kind in ("proposed", "no_reactive"):
            buf = PB.build_buffer(train[:20], road, config, kind)
            buf = buf.select(PB.valid_demos(buf, config))
            _assert_same(buf, P.irl_for(config))
            w, _ = fit_maxent(buf, P.irl_for(config))
            _assert_same_scores(PB.build_buffer(_test, road, config, kind), w)
