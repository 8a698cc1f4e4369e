"""Per-message publication schedule in whole sim milliseconds.

A message due at time d is sent at the first tick t >= d; the next one is then due at d + period,
so a period that is not a multiple of the tick keeps its average rate without drifting. A message
still due after that (the tick is coarser than its period) restarts its phase instead of bursting.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

ODOMETRY = mav.MAVLINK_MSG_ID_ODOMETRY

# Defaults in ms. ODOMETRY comes first: its sample is what the other pose messages report.
DEFAULT_PERIOD_MS: dict[int, int] = {
    ODOMETRY: 20,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100,
    mav.MAVLINK_MSG_ID_ATTITUDE: 100,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 200,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1000,
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1000,
    mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 5000,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 5000,
}

# REQUEST_DATA_STREAM ids -> messages. ODOMETRY is in no legacy stream (it sets the lockstep step).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_DATA_STREAM_POSITION: (
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    ),
    mav.MAV_DATA_STREAM_EXTRA1: (mav.MAVLINK_MSG_ID_ATTITUDE,),
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (mav.MAVLINK_MSG_ID_SYS_STATUS,),
}
DATA_STREAMS[mav.MAV_DATA_STREAM_ALL] = tuple(m for ids in DATA_STREAMS.values() for m in ids)


class Streams:
    def __init__(self, odometry_period_ms: int = 20) -> None:
        self.default_ms = dict(DEFAULT_PERIOD_MS)
        self.default_ms[ODOMETRY] = odometry_period_ms
        self.period_ms = dict(self.default_ms)
        self.enabled = dict.fromkeys(self.period_ms, True)
        self._next = dict.fromkeys(self.period_ms, 0)

    def __contains__(self, msg_id: int) -> bool:
        return msg_id in self.period_ms

    def set_interval_us(self, msg_id: int, interval_us: float, now_ms: int) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: 0 = default, -1 = off, > 0 = period in us."""
        if msg_id not in self.period_ms or not (interval_us == -1 or interval_us >= 0):
            return False
        if interval_us == -1:
            self.enabled[msg_id] = False
            return True
        ms = self.default_ms[msg_id] if interval_us == 0 else max(1, round(interval_us / 1000.0))
        self.period_ms[msg_id] = ms
        self.enabled[msg_id] = True
        self._next[msg_id] = now_ms + ms
        return True

    def set_rate_hz(self, msg_id: int, rate_hz: float, now_ms: int) -> bool:
        if rate_hz <= 0:
            return self.set_interval_us(msg_id, -1, now_ms)
        return self.set_interval_us(msg_id, 1e6 / rate_hz, now_ms)

    def due(self, now_ms: int) -> list[int]:
        """Ids due at this tick, disabled ones included (a disabled ODOMETRY still samples)."""
        out = []
        for msg_id, nxt in self._next.items():
            if nxt <= now_ms:
                out.append(msg_id)
                period = self.period_ms[msg_id]
                nxt += period
                self._next[msg_id] = nxt if nxt > now_ms else now_ms + period
        return out
