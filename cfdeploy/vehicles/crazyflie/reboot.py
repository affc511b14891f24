"""Rebooting a Crazyflie without touching it: cflib's power switch, over the radio (or the virtual one's UDP).

A flight with the emergency-stop keepalive leaves the real firmware locked 1 s
after the last keepalive ("Locked, reboot required"), as does any emergency
stop: only a reboot clears it. cflib's ``PowerSwitch.stm_power_cycle`` has the
radio chip power the main processor down and up again (the battery stays in),
so the next flight finds a fresh firmware. ``power_cycle`` does that and says
what it did, in a record for the run's manifest; a vehicle that does not
answer is a record that says so, never an exception out of a flight that has
already ended.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from cfdeploy.vehicles.crazyflie.cflib_quirks import init_drivers_once

BOOT_S = 1.5  # a Crazyflie's firmware answers this long after the power switch boots it (the virtual one at once)


def power_cycle(uri: str, why: str, clock_now_s: float | None = None) -> dict[str, Any]:
    """Power-cycle the Crazyflie at ``uri`` (its main processor, through the radio chip); a record of what happened."""
    init_drivers_once()
    from cflib.utils.power_switch import PowerSwitch

    started = time.monotonic()
    record: dict[str, Any] = {"why": why, "how": "cflib PowerSwitch.stm_power_cycle (the radio chip powers the STM32 off, then on)"}
    if clock_now_s is not None:
        record["t_s"] = clock_now_s
    try:
        switch = PowerSwitch(uri)
        try:
            switch.stm_power_cycle()
        finally:
            # Closing the driver joins its receive thread (a second over UDP): nothing waits on it.
            threading.Thread(target=switch.close, name="cflib-power-switch-close", daemon=True).start()
    except Exception as exc:  # no Crazyradio, no answer: the next flight will find it locked and say so
        record.update(done=False, error=next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__))
    else:
        record["done"] = True
    record["took_s"] = time.monotonic() - started
    return record
