"""What a Crazyflie's own failsafe did while the host could not see it, from the supervisor's state it logs.

The firmware's supervisor reports itself locked (``supervisor.info`` bit 6,
as cflib's ``Supervisor`` decodes it) once its commander watchdog, its
emergency-stop keepalive's watchdog or an emergency stop cut the motors. A
host that was stopped (SIGSTOP, a starved process) and comes back sees the
samples the vehicle sent meanwhile, late; the first one that says "locked",
sent before the host's own emergency stop, dates the vehicle's own cut.
``OwnFailsafeWatch`` keeps those times and says it in words.
"""

from __future__ import annotations

SUPERVISOR_INFO = "supervisor.info"  # logged where the firmware offers it (2023 and later)
LOCKED_BIT = 6


def is_locked(info: int | None) -> bool:
    """The supervisor's state bits say the vehicle is locked (a reboot is the way out)."""
    return info is not None and bool(int(info) >> LOCKED_BIT & 1)


class OwnFailsafeWatch:
    """The times that tell the vehicle's own cut from the host's: the first "locked" sample, the host's emergency
    stop, the host's last setpoint and the altitude then (all on the loop's clock)."""

    def __init__(self) -> None:
        self.locked_sent_s: float | None = None
        self.host_stop_s: float | None = None
        self.last_setpoint_s: float | None = None
        self.z_at_last_setpoint_m: float | None = None

    def sample(self, sent_s: float, info: int | None) -> None:
        if self.locked_sent_s is None and is_locked(info):
            self.locked_sent_s = sent_s

    def setpoint(self, now_s: float, z_m: float | None) -> None:
        self.last_setpoint_s, self.z_at_last_setpoint_m = now_s, z_m

    def host_stop(self, now_s: float) -> None:
        if self.host_stop_s is None:
            self.host_stop_s = now_s

    def said(self, z_now_m: float | None) -> str | None:
        """What the vehicle's own failsafe did, in words, or None where it did nothing before the host's own stop."""
        locked = self.locked_sent_s
        if locked is None or (self.host_stop_s is not None and locked >= self.host_stop_s):
            return None
        said = "the vehicle's own failsafe cut its motors and locked it"
        if self.last_setpoint_s is not None:
            said += f" {locked - self.last_setpoint_s:.2f} s after the host's last setpoint"
        said += " (its supervisor reports locked)"
        before = self.z_at_last_setpoint_m
        if z_now_m is not None and before is not None and before - z_now_m > 0.05:
            said += f"; it fell from {before:.2f} m to {round(z_now_m, 2) + 0.0:.2f} m"  # + 0.0: never "-0.00"
        return said
