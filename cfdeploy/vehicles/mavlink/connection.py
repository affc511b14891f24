"""The pymavlink connection to one autopilot, opened under its own deadline: every failure one line (``BadInput``).

A UDP socket is made at once; a TCP connect or a serial open can block, so
they run on a thread under the connect deadline. pymavlink's TCP link prints
"EOF on TCP socket" and reads empty forever once the peer closes: the
connection raises instead, which the receive thread (``link.py``) reports
once. MAVLink 2 is forced where pymavlink was imported before it was asked for.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.vehicles.mavlink.protocol import GCS_COMPONENT_ID, GCS_SYSTEM_ID, mavutil
from cfdeploy.vehicles.mavlink.uri import Connection


def first_line(text: Any) -> str:
    return next((line.strip() for line in str(text).splitlines() if line.strip()), str(type(text).__name__))


def open_connection(connection: Connection, deadline: float, connect_timeout_s: float) -> Any:
    """pymavlink's connection for ``connection``, opened by ``deadline`` (monotonic); BadInput in one line otherwise."""
    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":  # imported before MAVLINK20 was set
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    c = connection
    result: dict[str, Any] = {}

    def connect() -> None:
        try:
            kwargs: dict[str, Any] = {"source_system": GCS_SYSTEM_ID, "source_component": GCS_COMPONENT_ID,
                                      "autoreconnect": False, "dialect": "ardupilotmega"}
            if c.kind == "serial":
                kwargs["baud"] = c.baud
            if c.kind == "tcp":
                kwargs["retries"] = 0  # one try; pymavlink otherwise prints and sleeps between them
            result["conn"] = mavutil.mavlink_connection(c.device, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - every failure is the user's link, said in one line
            result["error"] = exc

    if c.kind in ("udpin", "udpout", "udpbcast"):
        connect()  # binding or making a socket never blocks
    else:  # a TCP connect or a serial open can block: under the deadline, on a thread
        opener = threading.Thread(target=connect, name="mavlink-connect", daemon=True)
        opener.start()
        opener.join(max(deadline - time.monotonic(), 0.1))
        if opener.is_alive():
            raise BadInput(f"no vehicle answered at {c.uri} within {connect_timeout_s:g} s (the connection did not open)")
    if "error" not in result and hasattr(result["conn"], "handle_eof"):
        # pymavlink's TCP link prints "EOF on TCP socket" and reads empty forever when the peer closes:
        # make it an error the receive thread reports, once.
        def peer_closed() -> None:
            raise ConnectionError("the peer closed the connection")

        result["conn"].handle_eof = peer_closed
        result["conn"].handle_disconnect = peer_closed
    if "error" in result:
        exc = result["error"]
        what = {"udpin": "cannot listen on", "tcpin": "cannot listen on", "serial": "cannot open"}.get(c.kind, "cannot reach")
        target = c.device if c.kind == "serial" else f"{c.host}:{c.port}"
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else first_line(exc)
        raise BadInput(f"{c.uri}: {what} {target}: {reason}")
    return result["conn"]
