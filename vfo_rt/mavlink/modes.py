"""ArduPilot Rover's flight-mode numbers, the ones the service speaks in both directions.

Taken from pymavlink's ROVER_MODE enum so that no module writes the numbers by hand.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

MANUAL: int = mav.ROVER_MODE_MANUAL  # 0
HOLD: int = mav.ROVER_MODE_HOLD  # 4
AUTO: int = mav.ROVER_MODE_AUTO  # 10
GUIDED: int = mav.ROVER_MODE_GUIDED  # 15

NAMES: dict[int, str] = {
    value: name[len("ROVER_MODE_"):]
    for name, value in vars(mav).items()
    if name.startswith("ROVER_MODE_") and name != "ROVER_MODE_ENUM_END"
}


def name(mode: int) -> str:
    """'HOLD' for 4; 'mode 99' for a number Rover does not have."""
    return NAMES.get(mode, f"mode {mode}")
