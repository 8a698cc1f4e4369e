"""Mission-transfer scenarios: upload_loss (a lossy link mid-upload) and two_gcs (a second
ground station's upload while one is under way).
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.fault_relay import UdpRelay
from tools.reliability.missions import (
    _download,
    random_mission,
    shifted_sima,
    sima,
)
from tools.reliability.rig import (
    CLEAN,
    CORRUPT,
    LO,
    START,
    SUCCESS,
    UNCONFIRMED,
    Checks,
    ScenarioResult,
    Trial,
    log,
    trial_gcs,
    trial_harness,
)
from vfo_rt.cli.mission_client import (
    ITEM_TIMEOUT_S,
    MissionTransferError,
    connect,
    upload,
)
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing import (
    GroundStation,
    same_mission,
    start_service,
    start_sim,
)


# ---- scenario 1: upload_loss ----------------------------------------------------------------
def upload_loss(
    trials: int = 100,
    *,
    loss: float = 0.2,
    min_items: int = 5,
    max_items: int = 50,
    seed: int = 1,
    client_timeout_s: float = ITEM_TIMEOUT_S,
) -> ScenarioResult:
    """Mission uploads through a UdpRelay losing `loss` of the datagrams each way; after each
    one, what the service holds is downloaded directly (no relay) and compared. The client
    waits client_timeout_s for each reply (the protocol default 1.5 s unless told)."""
    t0 = time.monotonic()
    rng = random.Random(seed)
    out: list[Trial] = []
    notes: list[str] = []
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--start", START)
        _svc, gport = start_service(rig, port, "--no-state")
        relay = UdpRelay(0, (LO, gport), seed=seed, drop=loss).start()
        rig.stack.callback(relay.stop)
        lossy = connect(f"udpout:{LO}:{relay.port}", source_system=255, source_component=190)
        rig.stack.callback(lossy.close)
        check = trial_gcs(gport, sysid=250)
        rig.stack.callback(check.close)
        check.wait_service()
        previous = sima()
        upload(check.conn, previous)  # a known mission to start from
        held = _download(check.conn)
        if held is None or not same_mission(held, previous):
            raise RuntimeError("could not set up the initial mission")
        unconfirmed = 0
        durations = []
        for i in range(trials):
            small = i % 2 == 0  # alternate small and large missions
            lo, hi = (
                (min_items, max(min_items, (min_items + max_items) // 3))
                if small
                else (min((min_items + max_items) // 2, max_items), max_items)
            )
            if i % 4 == 1:
                items = shifted_sima(rng)
            else:
                items = random_mission(rng, rng.randint(lo, hi))
            ts = time.monotonic()
            error: MissionTransferError | None = None
            try:
                upload(lossy, items, timeout_s=client_timeout_s)
            except MissionTransferError as exc:
                error = exc
            durations.append(time.monotonic() - ts)
            held = _download(check.conn)
            info = {
                "items": len(items),
                "seconds": round(durations[-1], 2),
                "error": None if error is None else str(error),
            }
            if held is None:  # cannot judge the trial; a lossless download should not fail
                out.append(Trial(CLEAN, ["direct download (no loss) failed"], info))
                continue
            if error is None and same_mission(held, items):
                out.append(Trial(SUCCESS, [], info))
                previous = items
            elif error is not None and same_mission(held, previous):
                out.append(Trial(CLEAN, [f"upload failed cleanly: {error}"], info))
            elif error is not None and same_mission(held, items):
                # The vehicle took it and every copy of its final ACK was lost: consistent,
                # only the ground station does not know (a download tells it).
                unconfirmed += 1
                out.append(Trial(UNCONFIRMED, [f"final ACK lost: {error}"], info))
                previous = items
            else:
                why = (
                    "accepted but holds a different mission"
                    if error is None
                    else (f"failed ({error}) and holds neither the old nor the new mission")
                )
                out.append(Trial(CORRUPT, [why], info))
                previous = held
            if error is not None:
                time.sleep(0.3)  # let the service's side of a broken transfer time out
        c2t, t2c = relay.to_target, relay.to_client
        notes.append(f"lost {c2t.dropped}/{c2t.received} up, {t2c.dropped}/{t2c.received} down")
        if durations:
            notes.append(f"upload mean {sum(durations) / len(durations):.1f} s")
        if unconfirmed:
            notes.append(f"{unconfirmed} unconfirmed (final ACK lost, new mission held)")
    return ScenarioResult("upload_loss", out, time.monotonic() - t0, notes)



# ---- scenario 7: two_gcs --------------------------------------------------------------------
def two_gcs(trials: int = 1, *, items: int = 10, item_delay_s: float = 0.1) -> ScenarioResult:
    """Two ground stations upload at once: the second is refused while the first (slow, one
    item per request, item_delay_s late) is in progress, and the first completes."""
    t0 = time.monotonic()
    out: list[Trial] = []
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--start", START)
        _svc, gport = start_service(rig, port, "--no-state")
        a = trial_gcs(gport, sysid=255)
        b = trial_gcs(gport, sysid=254)
        rig.stack.callback(a.close)
        rig.stack.callback(b.close)
        a.wait_service()
        b.wait_service()
        rng = random.Random(7)
        for _ in range(trials):
            out.append(_two_gcs_trial(a, b, rng, items, item_delay_s))
            log(f"two_gcs: {out[-1].outcome} {out[-1].problems} {out[-1].info}")
    return ScenarioResult("two_gcs", out, time.monotonic() - t0)


def _slow_upload(
    conn: Any,
    items: Sequence[MissionItem],
    delay_s: float,
    midway: threading.Event,
    result: dict[str, Any],
) -> None:
    """Upload answering each request only after delay_s; result['ack'] = final ACK type."""
    from vfo_rt.mission.items import to_mission_item, to_mission_item_int

    me = conn.source_system
    deadline = time.monotonic() + 10.0 + len(items) * (delay_s + 1.0)
    conn.mav.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
    while time.monotonic() < deadline:
        m = conn.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
            blocking=True,
            timeout=0.1,
        )
        if m is None or m.target_system != me or m.get_srcSystem() != 1:
            continue
        if m.get_type() == "MISSION_ACK":
            result["ack"] = int(m.type)
            return
        seq = int(m.seq)
        result.setdefault("requests", []).append(seq)
        if seq >= 2:
            midway.set()
        time.sleep(delay_s)
        enc = to_mission_item_int if m.get_type() == "MISSION_REQUEST_INT" else to_mission_item
        conn.mav.send(enc(replace(items[seq], seq=seq), 1, 1))
    result["ack"] = None


def _two_gcs_trial(a: GroundStation, b: GroundStation, rng: random.Random, n: int, delay_s: float) -> Trial:
    checks = Checks()
    items_a = random_mission(rng, n)
    items_b = random_mission(rng, max(5, n // 2))
    midway = threading.Event()
    result: dict[str, Any] = {}
    worker = threading.Thread(
        target=_slow_upload, args=(a.conn, items_a, delay_s, midway, result), daemon=True
    )
    worker.start()
    try:
        if checks.need(midway.wait(10.0), "first upload never got going"):
            try:
                upload(b.conn, items_b)
                checks.safe(False, "second ground station's upload accepted mid-transfer")
            except MissionTransferError as exc:
                checks.info["second"] = exc.result_name
                checks.safe(
                    exc.result_code == mav.MAV_MISSION_DENIED,
                    f"second upload failed with {exc.result_name}, not DENIED",
                )
            checks.info["in_progress"] = worker.is_alive()
            checks.need(worker.is_alive(), "first upload ended before the second was refused")
    finally:
        worker.join(30.0)
    ack = result.get("ack")
    checks.info["first_ack"] = ack
    checks.need(ack == mav.MAV_MISSION_ACCEPTED, f"first upload ended with {ack}")
    held = _download(b.conn)
    if ack == mav.MAV_MISSION_ACCEPTED:
        checks.safe(
            held is not None and same_mission(held, items_a),
            "after the first upload the vehicle holds something else",
        )
    # With the first one done, the second ground station may upload.
    try:
        upload(b.conn, items_b)
        held = _download(a.conn)
        checks.safe(held is not None and same_mission(held, items_b), "second upload mismatch")
    except MissionTransferError as exc:
        checks.need(False, f"second upload refused after the first finished: {exc}")
    return checks.trial()


