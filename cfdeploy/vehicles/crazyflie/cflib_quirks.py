"""What the cflib backend works around in cflib itself (docs/crazyflie.md): its drivers, its logging, its link errors.

- ``init_drivers_once``: ``cflib.crtp.init_drivers()`` appends its drivers on every call;
- ``quiet_cflib``: cflib logs link errors with tracebacks through Python's last-resort handler;
- ``deferred_link_errors``: cflib calls its link-error handler from inside ``send_packet`` while it
  holds the send lock, and the handler joins the ping thread, which waits for that lock: the caller
  deadlocks. The handler runs on a thread of its own instead, once.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable


def deferred_link_errors(handler: Callable[[str], None]) -> Callable[[str], None]:
    """``handler`` run on its own thread for the first link error; later ones are dropped (the link is gone)."""
    taken = threading.Lock()

    def on_error(message: str) -> None:
        if taken.acquire(blocking=False):
            threading.Thread(target=handler, args=(message,), name="cflib-link-error", daemon=True).start()

    return on_error


def init_drivers_once() -> None:
    """cflib.crtp.init_drivers() appends its drivers on every call: call it once per process."""
    import cflib.crtp
    from cflib.crtp.udpdriver import UdpDriver

    if not any(cls is UdpDriver for cls in cflib.crtp.CLASSES):
        cflib.crtp.init_drivers()


def quiet_cflib() -> None:
    """cflib logs link errors with tracebacks through Python's last-resort handler (stderr); the
    backend reports every one of them itself, in one line, so cflib's own go nowhere."""
    log = logging.getLogger("cflib")
    if not any(isinstance(h, logging.NullHandler) for h in log.handlers):
        log.addHandler(logging.NullHandler())
    log.propagate = False
