"""A Crazyflie's URI: ``radio://DONGLE/CHANNEL/RATE/ADDRESS`` or ``udp://HOST:PORT``, checked before anything is opened.

Every problem is one line (``BadInput``). This module never imports cflib.
"""

from __future__ import annotations

import re

from cfdeploy.runtime.errors import BadInput

DEFAULT_URI = "radio://0/80/2M/E7E7E7E7E7"
_RADIO_URI = re.compile(r"^radio://(?P<dev>\d+|\*)/(?P<channel>\d+)(?:/(?P<rate>250K|1M|2M))?(?:/(?P<address>[0-9A-Fa-f]{1,10}))?(?:\?.*)?$")
_UDP_URI = re.compile(r"^udp://(?P<host>[A-Za-z0-9.\-]+):(?P<port>\d+)$")


def check_uri(uri: str) -> str:
    """``uri`` if cflib can open it (radio:// or udp://), else BadInput naming the problem."""
    uri = str(uri).strip()
    match = _RADIO_URI.match(uri)
    if match:
        if int(match["channel"]) > 125:
            raise BadInput(f"--uri {uri}: a radio channel is between 0 and 125, not {match['channel']}")
        return uri
    match = _UDP_URI.match(uri)
    if match:
        if not 1 <= int(match["port"]) <= 65535:
            raise BadInput(f"--uri {uri}: a UDP port is between 1 and 65535, not {match['port']}")
        return uri
    raise BadInput(
        f"--uri {uri!r} is not a Crazyflie URI; expected radio://DONGLE/CHANNEL/RATE/ADDRESS "
        f"(e.g. {DEFAULT_URI}) or udp://HOST:PORT (e.g. udp://127.0.0.1:19850)"
    )
