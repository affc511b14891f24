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
import warnings
from typing import Any, Callable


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


_WARNING_MODULES = r"(cflib|cfdeploy\.vehicles\.crazyflie)(\..*)?$"


class CflibWarnings:
    """While installed (a context manager): cflib's ``warnings.warn`` calls, from any of its threads, kept here (time,
    text) instead of printed in the middle of a flight's output; every other warning goes where it went before.

    cflib warns, for one, on every keepalive to a firmware older than CRTP protocol version 12 (its supervisor falls
    back to the localization port): the flight's record says it once, as an event.
    """

    def __init__(self, now: Callable[[], float]) -> None:
        self.now = now
        self.seen: list[tuple[float, str]] = []
        self._texts: set[str] = set()
        self._previous: Any = None
        self._filter: Any = None

    def _show(self, message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
        # cflib warns with a stacklevel that names its caller: this backend's files, or cflib's own.
        parts = str(filename).replace("\\", "/").split("/")
        if "cflib" in parts or ("vehicles" in parts and "crazyflie" in parts):
            text = " ".join(str(message).split())
            if text not in self._texts:
                self._texts.add(text)
                self.seen.append((self.now(), text))
            return
        self._previous(message, category, filename, lineno, file, line)

    def __enter__(self) -> "CflibWarnings":
        self._previous = warnings.showwarning
        warnings.showwarning = self._show
        # Every time, not once per place: a second flight in the same process records them as the first did.
        warnings.filterwarnings("always", module=_WARNING_MODULES)
        self._filter = warnings.filters[0]
        return self

    def __exit__(self, *exc: object) -> None:
        if warnings.showwarning is self._show:
            warnings.showwarning = self._previous
        if self._filter in warnings.filters:
            warnings.filters.remove(self._filter)
            warnings._filters_mutated()
