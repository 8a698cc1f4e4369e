"""--gcs-allow: only listed ground-station system ids may change state; others still watch."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import SimClock
from vfo_rt.io.memlink import MemoryLink, encoder
from vfo_rt.service.service import Service, ServiceConfig


def test_only_allowed_system_ids_change_state():
    clock = SimClock(5.0)
    gcs = MemoryLink(1, 1)
    svc = Service(ServiceConfig(gcs_allow=frozenset({255})), MemoryLink(1, 191), [gcs],
                  clock=clock, wall=clock)
    other, allowed = encoder(42, 190), encoder(255, 190)
    for enc, value in ((other, 0.2), (allowed, 0.3)):
        gcs.inbox.append(bytes(mav.MAVLink_param_set_message(1, 1, b"WP_SPEED", value, 9).pack(enc)))
        gcs.inbox.append(bytes(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(enc)))
        clock.advance(1.0)
        svc.tick(clock.now(), clock.now())
        if enc is other:
            assert svc.params.get("WP_SPEED") == pytest.approx(0.4)
            assert svc.counters.gcs_refused == 1
    assert svc.params.get("WP_SPEED") == pytest.approx(0.3)
    sent = {m.get_type() for m in gcs.decode_sent()}
    assert "HEARTBEAT" in sent  # telemetry flows to everyone
