"""The firmware's origin (GPS_GLOBAL_ORIGIN / HOME_POSITION) is taken only when it is a place."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.firmware_side import EV_ORIGIN, FirmwareSide

FW = mav.MAVLink(None, srcSystem=1, srcComponent=1)


def _decoded(msg):
    rx = mav.MAVLink(None)
    return rx.parse_buffer(bytes(msg.pack(FW)))[0]


def test_origin_taken_when_valid_and_garbage_ignored():
    fw = FirmwareSide(1)
    fw.handle(_decoded(mav.MAVLink_gps_global_origin_message(524000000, 169500000, 0)), 0.0)
    assert fw.origin_latlon == (52.4, 16.95) and fw.events.count(EV_ORIGIN) == 1
    # a latitude of -152.6 deg (int32 garbage) or a pole must not replace it
    for lat, lon in ((-1526000000, 169500000), (900000000, 0), (524000000, 1810000000)):
        fw.handle(_decoded(mav.MAVLink_gps_global_origin_message(lat, lon, 0)), 0.0)
    assert fw.origin_latlon == (52.4, 16.95) and fw.events.count(EV_ORIGIN) == 1
    fresh = FirmwareSide(1)
    fresh.handle(_decoded(mav.MAVLink_home_position_message(
        -1526000000, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)), 0.0)
    assert fresh.origin_latlon is None
