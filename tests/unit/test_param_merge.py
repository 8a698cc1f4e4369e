"""ParamMerge: the firmware's parameters and the VFO ones as one list (sans-IO, fed messages)."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink import param_merge as pm
from vfo_rt.mavlink.param_server import ParamServer
from vfo_rt.mavlink.params import ParamStore

FW = mav.MAVLink(None, srcSystem=1, srcComponent=1)
GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)
REAL32 = mav.MAV_PARAM_TYPE_REAL32
# A small ArduPilot-like list: WP_SPEED and SYSID_THISMAV are also VFO names (shadowed).
FW_PARAMS = [("SCHED_LOOP_RATE", 50.0), ("WP_SPEED", 2.0), ("GUID_TIMEOUT", 3.0),
             ("ATC_STR_RAT_MAX", 120.0), ("SYSID_THISMAV", 1.0), ("BATT_MONITOR", 4.0)]


def rx(link: Any, msg: Any) -> Any:
    return mav.MAVLink(None).parse_buffer(bytes(msg.pack(link)))[0]


class FakeFirmware:
    def __init__(self, params: list[tuple[str, float]], drop: set[int] = frozenset()) -> None:
        self.params = dict(params)
        self.order = [n for n, _ in params]
        self.drop = set(drop)  # indices lost in the first list send

    def value(self, name: str, index: int | None = None) -> Any:
        i = self.order.index(name) if index is None else index
        return rx(FW, mav.MAVLink_param_value_message(name.encode(), self.params[name], REAL32,
                                                      len(self.order), i))

    def answer(self, msgs: list[Any]) -> list[Any]:
        out = []
        for m in msgs:
            t = m.get_type()
            if t == "PARAM_REQUEST_LIST":
                out += [self.value(n) for i, n in enumerate(self.order) if i not in self.drop]
                self.drop.clear()
            elif t == "PARAM_REQUEST_READ":
                name = m.param_id if m.param_index == -1 else self.order[m.param_index]
                name = name.rstrip("\x00") if isinstance(name, str) else name.decode()
                if name in self.params:
                    out.append(self.value(name))
            elif t == "PARAM_SET":
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode()
                if name in self.params:
                    self.params[name] = m.param_value
                    out.append(self.value(name))
        return out


def rig(params=FW_PARAMS, drop=frozenset()) -> tuple[pm.ParamMerge, FakeFirmware, float]:
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    fw = FakeFirmware(params, set(drop))
    t = 0.0
    for m in fw.answer(merge.start(t)):
        merge.handle_firmware(m, t)
    for _ in range(12):
        t += 0.5
        for m in fw.answer(merge.poll(t).to_firmware):
            merge.handle_firmware(m, t)
    return merge, fw, t


def station_list(merge: pm.ParamMerge, t: float) -> list[Any]:
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_request_list_message(1, 1)), t)
    got = [o.msg for o in out.to_stations]
    for _ in range(200):
        more = merge.poll(t).to_stations
        if not more:
            break
        got += [o.msg for o in more]
    return got


def test_one_list_with_consistent_count_and_indices():
    merge, _, t = rig()
    v = len(merge.vfo.store)
    got = station_list(merge, t)
    assert len(got) == v + 4 == merge.count  # WP_SPEED and SYSID_THISMAV are shadowed
    assert {m.param_count for m in got} == {merge.count}
    assert sorted(m.param_index for m in got) == list(range(merge.count))
    names = [m.param_id for m in got]
    assert names.count("WP_SPEED") == 1 and "GUID_TIMEOUT" in names and "VFO_K1" in names
    wp = next(m for m in got if m.param_id == "WP_SPEED")
    assert wp.param_value == merge.vfo.store.get("WP_SPEED")  # the VFO one, not the firmware's


def test_set_and_read_routed_by_name():
    merge, fw, t = rig()
    # a firmware name goes to the firmware, its answer comes back re-indexed, to every station
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_set_message(
        1, 1, b"GUID_TIMEOUT", 1.5, REAL32)), t)
    assert out.to_stations == [] and [m.param_id for m in out.to_firmware] == ["GUID_TIMEOUT"]
    answers = [merge.handle_firmware(m, t) for m in fw.answer(out.to_firmware)][0]
    assert len(answers) == 1 and answers[0].dest is None
    a = answers[0].msg
    assert a.param_value == 1.5 and a.param_count == merge.count
    assert a.param_index == merge.index_of("GUID_TIMEOUT") >= len(merge.vfo.store)
    # a VFO name stays here
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_set_message(1, 1, b"VFO_K1", 12.0, REAL32)), t)
    assert out.to_firmware == [] and merge.vfo.store.get("VFO_K1") == 12.0
    assert out.to_stations[0].msg.param_count == merge.count
    # a shadowed name is the VFO parameter
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_set_message(1, 1, b"WP_SPEED", 0.3, REAL32)), t)
    assert out.to_firmware == [] and fw.params["WP_SPEED"] == 2.0
    # read by merged index of a firmware parameter: asked by name, answered to the asker
    idx = merge.index_of("BATT_MONITOR")
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_request_read_message(1, 1, b"", idx)), t)
    assert out.to_firmware[0].param_id == "BATT_MONITOR" and out.to_firmware[0].param_index == -1
    ans = merge.handle_firmware(fw.answer(out.to_firmware)[0], t)
    assert ans[0].dest == (255, 190) and ans[0].msg.param_index == idx
    # read by index of a VFO parameter: answered here with the merged count
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_request_read_message(1, 1, b"", 0)), t)
    assert out.to_firmware == [] and out.to_stations[0].msg.param_count == merge.count
    assert out.to_stations[0].dest == (255, 190)


def test_unanswered_read_is_answered_from_the_cache():
    merge, _, t = rig()
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_request_read_message(
        1, 1, b"GUID_TIMEOUT", -1)), t)
    assert out.to_firmware
    assert merge.poll(t + 0.5).to_stations == []
    late = merge.poll(t + pm.READ_TIMEOUT_S).to_stations
    assert [(o.msg.param_id, o.dest) for o in late] == [("GUID_TIMEOUT", (255, 190))]
    assert merge.poll(t + 5).to_stations == []  # once


def test_holes_in_the_firmware_list_are_filled_by_index():
    merge, _, t = rig(drop={2, 5})
    assert merge.state == pm.READY and merge.count == len(merge.vfo.store) + 4
    assert merge.index_of("GUID_TIMEOUT") is not None and merge.index_of("BATT_MONITOR") is not None


def test_list_asked_during_the_fetch_waits_for_it():
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    fw = FakeFirmware(FW_PARAMS)
    asks = merge.start(0.0)
    early = merge.handle_station(rx(GCS, mav.MAVLink_param_request_list_message(1, 1)), 0.0)
    assert early.to_stations == []
    for m in fw.answer(asks):
        merge.handle_firmware(m, 0.01)
    got = [o.msg for o in merge.poll(0.02).to_stations]
    while more := merge.poll(0.03).to_stations:
        got += [o.msg for o in more]
    assert len(got) == merge.count == len(merge.vfo.store) + 4


def test_without_firmware_parameters_the_vfo_list_alone():
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    merge.start(0.0)
    merge.handle_station(rx(GCS, mav.MAVLink_param_request_list_message(1, 1)), 0.0)
    assert merge.poll(pm.ABSENT_AFTER_S - 0.1).to_stations == []
    got = merge.poll(pm.ABSENT_AFTER_S).to_stations
    while more := merge.poll(pm.ABSENT_AFTER_S).to_stations:
        got += more
    assert len(got) == len(merge.vfo.store) and merge.count == len(merge.vfo.store)
    # unknown names are the VFO server's to refuse, nothing goes to a silent firmware
    out = merge.handle_station(rx(GCS, mav.MAVLink_param_set_message(1, 1, b"NOPE", 1, REAL32)), 4)
    assert out.to_firmware == [] and out.to_stations[0].msg.get_type() == "STATUSTEXT"


def test_a_silent_firmware_is_asked_again_until_taken_as_absent():
    """A request lost on a radio link is not taken for "no parameters": it is repeated every
    ASK_EVERY_S, and nothing more once the firmware is taken to have none."""
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    assert [m.get_type() for m in merge.start(0.0)] == ["PARAM_REQUEST_LIST"]
    asks = []
    t = 0.0
    while t < pm.ABSENT_AFTER_S + 2.0:
        t = round(t + 0.05, 2)
        asks += [(t, m.get_type()) for m in merge.poll(t).to_firmware]
    n = round(pm.ABSENT_AFTER_S / pm.ASK_EVERY_S) - 1  # repeats before the deadline
    assert [a for _, a in asks] == ["PARAM_REQUEST_LIST"] * n
    assert [a for a, _ in asks] == [round(pm.ASK_EVERY_S * (k + 1), 2) for k in range(n)]
    assert merge.state == pm.READY


def test_a_firmware_that_answers_late_is_fetched_and_listed_again():
    """Taken as absent, then its PARAM_VALUE arrives (it was booting, or a radio dropped the
    asks): its list is fetched and the station that had the VFO-only list gets the merged one."""
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    fw = FakeFirmware(FW_PARAMS)
    merge.start(0.0)
    t = pm.ABSENT_AFTER_S
    merge.poll(t)
    assert len(station_list(merge, t)) == len(merge.vfo.store)
    assert merge.handle_firmware(fw.value("GUID_TIMEOUT"), t + 1) == []  # no broadcast spray
    assert merge.state == pm.FETCH
    out = merge.poll(t + 1)
    assert out.to_firmware == [] and out.to_stations == []  # its list is on its way
    for m in fw.answer([mav.MAVLink_param_request_list_message(1, 1)]):
        merge.handle_firmware(m, t + 1)
    assert merge.state == pm.READY and merge.count == len(merge.vfo.store) + 4
    sent = []
    while more := merge.poll(t + 1).to_stations:
        sent += more
    got = [o.msg for o in sent]
    assert {o.dest for o in sent} == {(255, 190)}
    assert sorted(m.param_index for m in got) == list(range(merge.count))
    assert {m.param_count for m in got} == {merge.count}


def test_unsolicited_firmware_change_reaches_every_station():
    merge, fw, t = rig()
    fw.params["SCHED_LOOP_RATE"] = 100.0
    out = merge.handle_firmware(fw.value("SCHED_LOOP_RATE"), t)
    assert [(o.dest, o.msg.param_value, o.msg.param_index) for o in out] == [
        (None, 100.0, merge.index_of("SCHED_LOOP_RATE"))]


def test_a_firmware_list_that_grows_is_listed_again():
    """ArduPilot's count goes 1224 -> 1240 on SITL as subsystems start, with new names between
    old ones: the merge lists it again, and a station's list has the new table only."""
    many = FW_PARAMS + [(f"XTRA_{i:02d}", float(i)) for i in range(50)]  # > one burst
    merge, fw, t = rig(many)
    assert merge.count == len(merge.vfo.store) + 54
    grown = many[:2] + [("EK3_SRC1_YAW", 1.0)] + many[2:]
    fw.params, fw.order = dict(grown), [n for n, _ in grown]
    early = merge.handle_station(rx(GCS, mav.MAVLink_param_request_list_message(1, 1)), t)
    assert len(early.to_stations) == pm.LIST_BURST  # the old table, being sent
    # a spontaneous PARAM_VALUE with the new count: the old table is dropped at once
    assert merge.handle_firmware(fw.value("EK3_SRC1_YAW"), t) == []
    assert merge.state == pm.FETCH
    out = merge.poll(t)
    assert [m.get_type() for m in out.to_firmware] == ["PARAM_REQUEST_LIST"]
    assert out.to_stations == []  # the half-sent list waits for the new one
    for m in fw.answer(out.to_firmware):
        merge.handle_firmware(m, t)
    assert merge.state == pm.READY and merge.count == len(merge.vfo.store) + 55
    got = []
    for _ in range(200):
        more = merge.poll(t).to_stations
        if not more:
            break
        got += [o.msg for o in more]
    assert len(got) == merge.count
    assert {m.param_count for m in got} == {merge.count}
    assert sorted(m.param_index for m in got) == list(range(merge.count))
    assert "EK3_SRC1_YAW" in {m.param_id for m in got}


def test_the_firmwares_first_heartbeat_asks_again_only_if_it_was_taken_as_absent():
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    merge.start(0.0)
    assert merge.firmware_heard(0.1) == []  # still fetching: the asks go on anyway
    merge.poll(pm.ABSENT_AFTER_S)
    assert merge.state == pm.READY and merge.fw_count is None
    assert [m.get_type() for m in merge.firmware_heard(5.0)] == ["PARAM_REQUEST_LIST"]
    known, _, _ = rig()
    assert known.firmware_heard(10.0) == []  # its list is known: nothing to ask


def test_a_firmware_rebooted_on_the_same_link_is_fetched_again_and_its_changes_told():
    """A serial line: the service's heartbeat goes on, so a station keeps its list. After the
    reboot the list is fetched again, a value that changed reaches every station (once, with
    its merged index), the unchanged ones are not sprayed, and the table keeps its shape."""
    merge, fw, t = rig()
    before = station_list(merge, t)
    fw.params["GUID_TIMEOUT"] = 5.0  # a value that takes effect at boot, changed before it
    fw.params["WP_SPEED"] = 9.0  # shadowed by the VFO one: not the stations' business
    asks = merge.firmware_restarted(t)
    assert [m.get_type() for m in asks] == ["PARAM_REQUEST_LIST"]
    assert merge.state == pm.FETCH
    told = []
    for m in fw.answer(asks):
        told += merge.handle_firmware(m, t)
    assert [(o.dest, o.msg.param_id, o.msg.param_value, o.msg.param_index) for o in told] == [
        (None, "GUID_TIMEOUT", 5.0, merge.index_of("GUID_TIMEOUT"))]
    assert merge.state == pm.READY
    after = station_list(merge, t)
    assert [(m.param_id, m.param_index) for m in after] == [
        (m.param_id, m.param_index) for m in before]
    assert {m.param_id: m.param_value for m in after}["GUID_TIMEOUT"] == 5.0
    assert merge.firmware_restarted(t) != []  # each reboot fetches again


def test_a_rebooted_firmware_that_stays_silent_keeps_the_table_it_had():
    merge, fw, t = rig()
    n = merge.count
    merge.firmware_restarted(t)
    for _ in range(20):  # it never answers: the holes are asked for, then it is left as it was
        t += 0.5
        merge.poll(t)
    assert merge.state == pm.READY and merge.count == n
    assert merge.name_at(merge.index_of("GUID_TIMEOUT")) == "GUID_TIMEOUT"


def test_a_reboot_during_a_fetch_leaves_the_fetch_to_go_on():
    merge = pm.ParamMerge(ParamServer(ParamStore(), 1, 1))
    merge.start(0.0)
    assert merge.firmware_restarted(0.1) == []  # already asking: the fetch goes on
    merge.poll(pm.ABSENT_AFTER_S)
    assert merge.state == pm.READY and merge.fw_count is None
    assert [m.get_type() for m in merge.firmware_restarted(5.0)] == ["PARAM_REQUEST_LIST"]
