"""The ``mavlink:`` URI: a pymavlink connection string, checked before anything is imported or opened.

``--uri mavlink:<pymavlink connection string>`` selects the MAVLink backend:
``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``,
or a serial device ``/dev/ttyACM0[,BAUD]`` (docs/mavlink.md, "Connection strings").
Every problem is one line (``BadInput``). This module never imports pymavlink.
"""

from __future__ import annotations

import ipaddress
import os
import re
from dataclasses import dataclass
from typing import Any

from cfdeploy.runtime.errors import BadInput

SCHEME = "mavlink:"
EXPECTED = (
    "mavlink:udpin:HOST:PORT (e.g. mavlink:udpin:127.0.0.1:14550, where SITL and telemetry bridges send), "
    "mavlink:udpout:HOST:PORT, mavlink:tcp:HOST:PORT, mavlink:tcpin:HOST:PORT, "
    "or mavlink:SERIAL_DEVICE[,BAUD] (e.g. mavlink:/dev/ttyACM0,115200)"
)

_NETWORK_KINDS = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "udpbcast": "udpbcast", "tcp": "tcp", "tcpin": "tcpin"}
_SERIAL = re.compile(r"^(?:serial:)?(?P<device>/dev/[^,:]+|COM\d+)(?:[,:](?P<baud>\d+))?$", re.IGNORECASE)
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


@dataclass(frozen=True)
class Connection:
    """A checked ``mavlink:`` URI."""

    uri: str  # as given, "mavlink:..."
    kind: str  # udpin, udpout, udpbcast, tcp, tcpin, serial
    device: str  # what pymavlink's mavlink_connection takes
    host: str | None = None
    port: int | None = None
    baud: int | None = None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "device": self.device, "host": self.host, "port": self.port, "baud": self.baud}


def is_mavlink_uri(uri: str) -> bool:
    return str(uri).strip().startswith(SCHEME)


def parse_connection(uri: str) -> Connection:
    """``uri`` (mavlink:<pymavlink connection string>) checked, or BadInput naming the problem. Opens nothing."""
    text = str(uri).strip()
    if not text.startswith(SCHEME):
        raise BadInput(f"--uri {text!r} is not a MAVLink URI; expected {EXPECTED}")
    rest = text[len(SCHEME):]
    if not rest:
        raise BadInput(f"--uri {text!r} names no connection after 'mavlink:'; expected {EXPECTED}")
    serial = _SERIAL.match(rest)
    if serial:
        device = serial["device"]
        baud = int(serial["baud"]) if serial["baud"] else 115200
        if not 50 <= baud <= 20_000_000:
            raise BadInput(f"--uri {text}: a serial baud rate is between 50 and 20000000, not {baud}")
        if device.startswith("/dev/") and not os.path.exists(device):
            raise BadInput(f"--uri {text}: there is no serial device {device} (is the autopilot plugged in?)")
        return Connection(text, "serial", device, baud=baud)
    kind, sep, address = rest.partition(":")
    if not sep or kind not in _NETWORK_KINDS:
        raise BadInput(f"--uri {text!r}: {kind!r} is not a pymavlink connection; expected {EXPECTED}")
    host, sep, port_text = address.rpartition(":")
    if not sep or not host or not port_text:
        raise BadInput(f"--uri {text}: {kind} needs HOST:PORT (e.g. mavlink:{kind}:127.0.0.1:14550)")
    if not port_text.isdigit():
        raise BadInput(f"--uri {text}: the port must be a number between 1 and 65535, not {port_text!r}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise BadInput(f"--uri {text}: a port is between 1 and 65535, not {port}")
    if "[" in host or ":" in host:
        raise BadInput(f"--uri {text}: pymavlink connects over IPv4 only, not to {host}")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise BadInput(f"--uri {text}: {host} is not an IPv4 address (four numbers 0 to 255)") from None
    elif not _HOSTNAME.match(host):
        raise BadInput(f"--uri {text}: {host!r} is not a host name or an IPv4 address")
    return Connection(text, _NETWORK_KINDS[kind], f"{kind}:{host}:{port}", host=host, port=port)


def check_connection_string(uri: str) -> str:
    """``uri`` if it is a well-formed mavlink: URI, else BadInput."""
    return parse_connection(uri).uri
