"""One vehicle, one pilot: a lock per vehicle URI on the host, taken before a flight sends anything.

A second ``cfdeploy fly`` on the URI of a flight already running would take
its link over (it happened: the first lost its telemetry and emergency
stopped at 0.5 m). ``VehicleLock`` is a file per URI in a per-user runtime
directory (``$XDG_RUNTIME_DIR``, else the temp directory), locked with
``fcntl.flock``: the kernel releases it when the process ends by any path,
SIGKILL included, so a dead flight never blocks the next. The file holds the
holder's pid, its URI and, once claimed, its run directory, which the
refusal names in one line. Leaving the context manager, by any path,
releases it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import tempfile
from pathlib import Path
from typing import IO

from cfdeploy.runtime.errors import BadInput


def lock_dir() -> Path:
    """The per-user runtime directory where the locks live: $XDG_RUNTIME_DIR where usable, else the temp directory."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime) and os.access(runtime, os.W_OK):
        return Path(runtime)
    return Path(tempfile.gettempdir())


def lock_path(uri: str) -> Path:
    """The lock file of a vehicle URI: readable, and unique (a hash of the URI beside its first characters)."""
    slug = re.sub(r"[^A-Za-z0-9]+", "_", uri).strip("_")[:60]
    digest = hashlib.sha1(uri.encode("utf-8")).hexdigest()[:10]
    return lock_dir() / f"cfdeploy-{os.getuid()}-{slug}-{digest}.lock"


class VehicleLock:
    """The host's lock on one vehicle URI for one flight (a context manager: entering takes it or raises BadInput)."""

    def __init__(self, uri: str) -> None:
        self.uri = uri
        self.path = lock_path(uri)
        self._file: IO[str] | None = None

    def __enter__(self) -> "VehicleLock":
        try:
            file = open(self.path, "a+", encoding="utf-8")
        except OSError as error:
            raise BadInput(f"cannot take the lock on {self.uri} at {self.path}: {error.strerror}") from None
        try:
            fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = " ".join(file.read().split()) or "a process that has not said who it is"
            file.close()
            raise BadInput(f"{self.uri} is already being flown ({holder}): one vehicle, one pilot; "
                           f"wait for that flight to end, or stop it") from None
        self._file = file
        self._write("connecting")
        return self

    def note_run(self, run_dir: Path) -> None:
        """Say which run directory the flight writes (the refusal of a second flight names it)."""
        self._write(str(run_dir))

    def _write(self, run: str) -> None:
        file = self._file
        if file is not None:
            file.seek(0)
            file.truncate()
            file.write(f"cfdeploy fly, pid {os.getpid()}, run directory {run}\n")
            file.flush()

    def __exit__(self, *exc: object) -> None:
        file, self._file = self._file, None
        if file is not None:
            file.seek(0)
            file.truncate()  # a reader between this and the unlock sees nobody
            fcntl.flock(file.fileno(), fcntl.LOCK_UN)
            file.close()
