"""What a Crazyflie's firmware is and offers: its version and device type, and the safety features of its protocol.

cflib fetches neither the firmware's version nor its device type; the
platform port answers both (older firmware does not: the manifest says
"unknown", with the CRTP protocol version the firmware gave of itself).
The protocol version says which safety features a flight has: the
supervisor port (arming, the emergency-stop keepalive) from version 12, a
fallback below it (docs/crazyflie.md).
"""

from __future__ import annotations

import threading
from typing import Any

from cfdeploy.vehicles.crazyflie.own_failsafe import SUPERVISOR_INFO

SUPERVISOR_PROTOCOL_VERSION = 12  # cflib's supervisor port from here; below, it falls back (and warns)
FIRMWARE_INFO_TIMEOUT_S = 0.3


def read_firmware_info(cf: Any, protocol_version: int | None, firmware: dict[str, str]) -> bool:
    """Ask a connected ``cf`` for its firmware version and device type, into ``firmware``; whether the version
    query was answered (unanswered, ``firmware_version`` says the ``protocol_version`` instead)."""
    from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

    got = threading.Event()
    names = {1: "firmware_version", 2: "device_type"}

    def on_platform(pk) -> None:
        if pk.channel == 1 and pk.data and pk.data[0] in names:
            firmware[names[pk.data[0]]] = bytes(pk.data[1:]).split(b"\0")[0].decode("utf-8", "replace")
            if len(firmware) == len(names):
                got.set()

    cf.add_port_callback(CRTPPort.PLATFORM, on_platform)
    try:
        for cmd in names:
            pk = CRTPPacket()
            pk.set_header(CRTPPort.PLATFORM, 1)
            pk.data = (cmd,)
            cf.send_packet(pk)
        got.wait(FIRMWARE_INFO_TIMEOUT_S)  # older firmware does not answer: the manifest says "unknown"
        answered = "firmware_version" in firmware
        if not answered and protocol_version is not None:
            # The version query unanswered: the protocol version is what the firmware said of itself.
            firmware["firmware_version"] = f"unknown (CRTP protocol version {protocol_version})"
        return answered
    finally:
        cf.remove_port_callback(CRTPPort.PLATFORM, on_platform)


def firmware_features(protocol_version: int | None, log_variables: tuple[str, ...], keepalive: bool,
                      answers_version_query: bool) -> dict[str, Any]:
    """The safety features the firmware offers a flight, as connecting found them (empty before it connected)."""
    if protocol_version is None:
        return {}
    supervisor = protocol_version >= SUPERVISOR_PROTOCOL_VERSION
    return {
        "supervisor_port": supervisor,  # arming, crash recovery, its state and the keepalive on port 9
        "supervisor_state_logged": SUPERVISOR_INFO in log_variables,  # a lock is seen at connect and in flight
        "emergency_stop_keepalive": ("supervisor port" if supervisor else "localization port (cflib's legacy fallback)")
                                    if keepalive else "off (--no-keepalive)",
        "arming": "supervisor port" if supervisor else "auto-armed (no arming request on this protocol version)",
        "answers_version_query": answers_version_query,
    }
