"""MAVLink 2 signing on the ground-station links: in-process with the real parser, and end to
end with the real service process and signing / unsigned pymavlink clients."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import SimClock
from vfo_rt.io.memlink import MemoryLink as ByteLink
from vfo_rt.io.memlink import encoder
from vfo_rt.mavlink.signing import (
    SigningKeyError,
    key_from_passphrase,
    link_signings,
    make_signing,
    parse_key,
    read_key,
    refused_count,
)
from vfo_rt.service.service import Service, ServiceConfig
from vfo_rt.testing import GroundStation as Gcs
from vfo_rt.testing import Harness as Processes
from vfo_rt.testing import start_service, start_sim

KEY = bytes(range(32))


def signed_encoder(key: bytes, link_id: int = 7) -> mav.MAVLink:
    enc = encoder(255, 190)
    enc.signing = make_signing(key, link_id)
    return enc


def param_set(enc: mav.MAVLink, value: float) -> bytes:
    return bytes(mav.MAVLink_param_set_message(1, 1, b"WP_SPEED", value, 9).pack(enc))


def rig():
    clock = SimClock(10.0)
    gcs = ByteLink(1, 1)
    (signing,) = link_signings(KEY.hex().encode(), 1)  # as build_service signs its links
    gcs.set_signing(signing)
    svc = Service(ServiceConfig(), ByteLink(1, 191), [gcs], clock=clock, wall=clock)
    return svc, gcs, clock


def run(svc, gcs, clock, frames):
    gcs.inbox.extend(frames)
    clock.advance(0.02)
    svc.tick(clock.now(), clock.now())
    return gcs.decode_sent()


def test_unsigned_and_badly_signed_writes_are_refused_and_counted():
    svc, gcs, clock = rig()
    unsigned = encoder(255, 190)
    wrong = signed_encoder(bytes(32))
    run(svc, gcs, clock, [param_set(unsigned, 0.3), param_set(wrong, 0.31),
                          bytes(mav.MAVLink_command_long_message(
                              1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(unsigned))])
    assert svc.params.get("WP_SPEED") == pytest.approx(0.4)
    assert not svc.armed
    assert refused_count(svc.gcs) == 3


def test_signed_writes_work_and_replays_are_refused():
    svc, gcs, clock = rig()
    good = signed_encoder(KEY)
    first = param_set(good, 0.3)
    gcs.inbox.append(first)
    clock.advance(0.02)
    svc.tick(clock.now(), clock.now())
    assert svc.params.get("WP_SPEED") == pytest.approx(0.3)
    assert gcs.sent and all(b[0] == 0xFD and b[2] & 0x01 for b in gcs.sent)  # all signed
    gcs.sent.clear()
    run(svc, gcs, clock, [param_set(good, 0.5)])
    assert svc.params.get("WP_SPEED") == pytest.approx(0.5)
    run(svc, gcs, clock, [first])  # replay of an old, validly signed frame
    assert svc.params.get("WP_SPEED") == pytest.approx(0.5)
    assert refused_count(svc.gcs) == 1


def test_forged_future_timestamp_cannot_lock_out_the_station():
    svc, gcs, clock = rig()
    good = signed_encoder(KEY)
    forger = signed_encoder(bytes(32))  # wrong key, same link id, clock far ahead
    forger.signing.timestamp = good.signing.timestamp + 10**9
    run(svc, gcs, clock, [param_set(forger, 0.2)])
    run(svc, gcs, clock, [param_set(good, 0.3)])
    assert svc.params.get("WP_SPEED") == pytest.approx(0.3)


def test_telemetry_and_read_requests_flow_unsigned():
    svc, gcs, clock = rig()
    unsigned = encoder(255, 190)
    out = run(svc, gcs, clock, [
        bytes(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(unsigned)),
        bytes(mav.MAVLink_param_request_read_message(1, 1, b"VFO_KP", -1).pack(unsigned)),
        bytes(mav.MAVLink_radio_status_message(0, 0, 0, 0, 0, 0, 0).pack(unsigned)),
    ])
    types = {m.get_type() for m in out}
    assert "HEARTBEAT" in types and "PARAM_VALUE" in types
    assert refused_count(svc.gcs) == 0


def test_key_files(tmp_path):
    assert parse_key(KEY) == KEY and parse_key(KEY.hex().encode() + b"\n") == KEY
    with pytest.raises(SigningKeyError):
        parse_key(b"short")
    f = tmp_path / "k"
    r = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "keygen", str(f), "--passphrase",
                        "rover"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert read_key(f) == key_from_passphrase("rover")
    assert f.stat().st_mode & 0o777 == 0o600
    r = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "keygen", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr


def test_signing_end_to_end(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    procs = Processes()
    signed = unsigned = None
    try:
        _sim, port = start_sim(procs, "--lockstep")
        _svc, gport = start_service(procs, port, "--clock", "vehicle", "--no-state",
                                    "--signing-key", str(keyfile))
        unsigned = Gcs(gport, sysid=254)
        unsigned.wait_heartbeat()  # telemetry reaches an unsigned station
        signed = Gcs(gport, sysid=255)
        signed.conn.setup_signing(KEY, sign_outgoing=True, link_id=3,
                                  initial_timestamp=None)
        signed.wait_heartbeat()
        # unsigned write: refused, no answer, value unchanged
        unsigned.conn.mav.param_set_send(1, 1, b"WP_SPEED", 0.25, mav.MAV_PARAM_TYPE_REAL32)
        # the command never reaches the service: no ACK
        assert unsigned.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=1.5) is None
        signed.conn.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
        pv = signed.recv(["PARAM_VALUE"], 5, cond=lambda m: m.param_id == "WP_SPEED")
        assert pv.param_value == pytest.approx(0.4)
        # signed write: accepted
        pv = signed.set_param("WP_SPEED", 0.3)
        assert pv is not None and pv.param_value == pytest.approx(0.3)
        deadline = time.monotonic() + 3
        hb = None
        while time.monotonic() < deadline and hb is None:
            hb = signed.recv(["HEARTBEAT"], 1, cond=lambda m: m._signed)
        assert hb is not None  # what the service sends is signed
    finally:
        for g in (signed, unsigned):
            if g is not None:
                g.close()
        procs.close()


def test_mavutil_accepts_key():
    # pymavlink's own setup_signing is what ground stations scripts use; keep it importable
    assert hasattr(mavutil.mavfile, "setup_signing")


def test_build_service_signs_every_ground_station_link(tmp_path):
    import argparse

    from vfo_rt.cli.cmd_run import add_run_options, build_service

    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    p = argparse.ArgumentParser()
    add_run_options(p)
    args = p.parse_args(["--vehicle", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0",
                         "--gcs", "udpin:127.0.0.1:0", "--no-state", "--signing-key",
                         str(keyfile), "--tlog", str(tmp_path / "run.tlog")])
    svc = build_service(args)
    try:
        assert len(svc.gcs) == 2
        assert all(link.signing is not None and link.mav.signing is link.signing
                   and link.signing.secret_key == KEY for link in svc.gcs)
        assert sorted(link.signing.link_id for link in svc.gcs) == [1, 2]
        assert svc.vehicle.signing is None and svc.vehicle.mav.signing.secret_key is None
        assert refused_count(svc.gcs) == 0
    finally:
        svc.close()
    assert (tmp_path / "run.tlog").exists()
