"""`vfo-rt mission upload / download / clear` against the real service and the real simulator,
and pymavlink's own mavwp loader reading what `download` writes."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pymavlink import mavwp

from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import Harness as Processes
from vfo_rt.testing import free_port, start_sim


def mission_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vfo_rt.cli", "mission", *args],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def service_port():
    procs = Processes()
    try:
        _sim, port = start_sim(procs, "--lockstep")
        gport = free_port()
        # the service sends to the tool's udpin port, as it does to QGroundControl's 14550
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}", "--gcs",
                     f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        yield gport
    finally:
        procs.close()


def same_rows(a, b) -> bool:
    return [(i.command, i.frame, round(i.x, 6), round(i.y, 6), round(i.param2, 6)) for i in a] == \
        [(i.command, i.frame, round(i.x, 6), round(i.y, 6), round(i.param2, 6)) for i in b]


def test_upload_download_clear_on_the_service(service_port, tmp_path):
    url = f"udpin:127.0.0.1:{service_port}"
    r = mission_cli("upload", "simB", "--connect", url)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "down.waypoints"
    r = mission_cli("download", str(out), "--connect", url)
    assert r.returncode == 0, r.stderr
    got = read_mission_file(out)
    assert same_rows(got, read_mission_file(builtin_mission("simB")))
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(out)) == len(got)  # pymavlink reads what we write
    assert [w.command for w in loader.wpoints] == [i.command for i in got]
    r = mission_cli("clear", "--connect", url)
    assert r.returncode == 0, r.stderr
    r = mission_cli("download", "--connect", url)
    assert r.returncode == 0 and len(read_mission_file_text(r.stdout)) <= 1


def read_mission_file_text(text: str):
    from vfo_rt.mission.files import parse_wpl

    return parse_wpl(text)


def test_upload_download_on_the_simulator(tmp_path):
    """The mission tools work with any MAVLink vehicle: here the simulator itself, over TCP."""
    procs = Processes()
    try:
        _sim, port = start_sim(procs)
        url = f"tcp:127.0.0.1:{port}"
        r = mission_cli("upload", "simA", "--connect", url)
        assert r.returncode == 0, r.stderr
        r = mission_cli("download", "--connect", url)
        assert r.returncode == 0, r.stderr
        assert same_rows(read_mission_file_text(r.stdout), read_mission_file(builtin_mission("simA")))
    finally:
        procs.close()


def test_cli_reports_what_the_service_says(service_port, tmp_path):
    """Accepted: the service's plan summary is shown. Refused: its reason (which item, which
    rule) reaches the user, not just the MISSION_ACK code; the old mission stays."""
    url = f"udpin:127.0.0.1:{service_port}"
    r = mission_cli("upload", "simA", "--connect", url)
    assert r.returncode == 0, r.stderr
    assert "vehicle: Mission: 5 WP, predicted" in r.stderr
    bad = tmp_path / "dup.waypoints"
    rows = ["QGC WPL 110", "0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1"]
    for seq in (1, 2):  # the same way-point twice
        rows.append(f"{seq}\t0\t1\t16\t0\t0.05\t0\t0\t1.5\t1.5\t0\t1")
    bad.write_text("\n".join(rows) + "\n")
    r = mission_cli("upload", str(bad), "--connect", url)
    assert r.returncode == 1
    assert "refused" in r.stderr and 'the vehicle says: "Mission rejected' in r.stderr, r.stderr
    assert "coincides with the previous" in r.stderr  # a long text, reassembled from chunks
    r = mission_cli("download", "--connect", url)
    assert r.returncode == 0
    assert same_rows(read_mission_file_text(r.stdout), read_mission_file(builtin_mission("simA")))
