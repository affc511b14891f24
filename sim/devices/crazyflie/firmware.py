"""What the Crazyflie's firmware does with setpoints: its commander and supervisor, without I/O.

The legacy thrust is locked after boot, and again after a notify-stop or a
watchdog shutdown, until a setpoint with thrust 0 arrives; thrust below 1000
is 0, above 60000 is 60000. More than 0.5 s without a setpoint levels out
and keeps the last thrust; more than 2 s stops the motors, and if they were
running the vehicle is locked until ``reboot()`` (further setpoints are
ignored). Emergency stop cuts the motors and locks; once the emergency-stop
watchdog has been fed, it must be fed at least every 1 s or it stops the
motors and locks.

The supervisor's state, ``supervisor.info`` (uint16), carries the bits
cflib's ``Supervisor`` decodes: 0 can be armed (not locked), 1 is armed,
2 is auto-armed (always: a Crazyflie 2.1+ arms itself), 3 can fly (armed and
not locked), 4 is flying (motors running), 6 is locked; tumbled (5) and
crashed (7) are never set.

The battery: the power manager reports low power (``pm.state`` 3) below
3.2 V loaded (``pm_state``); the voltage itself is the plant's.

The CRTP services (``commander``, ``supervisor``, ``param``...) turn packets
into calls on ``Firmware``; every call takes the time ``now_s`` on the
vehicle's clock, and every decision is logged as a ``DeviceEvent``.
"""

from __future__ import annotations

from sim.devices.vehicle_record import DeviceEvent

# Firmware constants (crtp_commander_rpyt.c, commander.h, supervisor).
MIN_THRUST = 1000
MAX_THRUST = 60000
LEVEL_OUT_S = 0.5  # COMMANDER_WDT_TIMEOUT_STABILIZE
SHUTDOWN_S = 2.0  # COMMANDER_WDT_TIMEOUT_SHUTDOWN
ESTOP_WATCHDOG_S = 1.0  # DEFAULT_EMERGENCY_STOP_TIMEOUT

# supervisor.info bits, as cflib's Supervisor decodes them.
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_AUTO_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 2, 3, 4
BIT_IS_TUMBLED, BIT_IS_LOCKED, BIT_IS_CRASHED = 5, 6, 7

PM_LOW_POWER_V = 3.2  # pm.state turns 3 (low power) below this loaded voltage


def pm_state(vbat_v: float) -> int:
    """The power manager's state as ``pm.state`` reports it: 3 (low power) below 3.2 V, else 0 (battery)."""
    return 3 if vbat_v < PM_LOW_POWER_V else 0


class Firmware:
    """The commander and supervisor logic of the firmware, without I/O.

    Every method takes the time ``now_s`` on the vehicle's clock; ``update``
    runs the watchdogs. ``motor_cmd`` is what the motors get; ``events`` is
    what happened, as ``DeviceEvent`` pairs.
    """

    def __init__(self) -> None:
        self.reboot(0.0)

    def power_off(self, now_s: float, how: str) -> None:
        """The STM32 (the firmware's processor) is off: motors off, nothing answers until ``reboot``."""
        self.powered = False
        self.setpoint_thrust = 0
        self.note(now_s, f"power: {how}")

    def reboot(self, now_s: float) -> None:
        self.powered = True  # the STM32 runs (the power switch's SYSOFF stops it, SYSON boots it: power.py)
        self.thrust_locked = True  # the legacy commander's lock, until a zero-thrust setpoint
        self.priority_disabled = True  # no active setpoint source (boot, notify-stop, timeout)
        self.armed = True  # a Crazyflie 2.1+ arms itself
        self.locked = False  # the supervisor's lock: only a reboot clears it
        self.lock_reason = ""
        self.emergency_stopped = False
        self.setpoint_thrust = 0  # after the lock, the cut and the clip
        self.attitude = (0.0, 0.0, 0.0)  # roll, pitch, yaw rate of the last setpoint
        self.setpoint_time_s: float | None = None
        self.watchdog = "none"  # none | ok | level_out | shutdown
        self.estop_deadline_s: float | None = None
        self.setpoint_count = 0
        self.unsupported_setpoint_count = 0
        self.last_thrust: int | None = None  # the raw thrust of the last legacy setpoint
        self.events: list[DeviceEvent] = [DeviceEvent(now_s, "boot")]

    def note(self, now_s: float, text: str) -> None:
        """Log an event (the firmware's own, or the link's and the packets' the device reports)."""
        self.events.append(DeviceEvent(now_s, text))

    # -- what the motors get --------------------------------------------------------
    @property
    def motor_cmd(self) -> int:
        if not self.powered or self.locked or not self.armed or self.watchdog in ("none", "shutdown"):
            return 0
        return self.setpoint_thrust

    @property
    def flying(self) -> bool:
        return self.motor_cmd > 0

    def info_bits(self) -> int:
        """The supervisor.info bit field (the bits cflib's Supervisor decodes)."""
        bits = 1 << BIT_AUTO_ARMED
        if not self.locked:
            bits |= 1 << BIT_CAN_BE_ARMED
            if self.armed:
                bits |= 1 << BIT_IS_ARMED | 1 << BIT_CAN_FLY
        if self.flying:
            bits |= 1 << BIT_IS_FLYING
        if self.locked:
            bits |= 1 << BIT_IS_LOCKED
        return bits

    # -- commands ---------------------------------------------------------------------
    def legacy_setpoint(self, now_s: float, roll: float, pitch: float, yawrate: float, thrust: int) -> None:
        self.setpoint_count += 1
        self.last_thrust = int(thrust)
        if self.locked:
            return
        if self.priority_disabled:
            self.thrust_locked = True
        if thrust == 0:
            self.thrust_locked = False
        if self.thrust_locked or thrust < MIN_THRUST:
            applied = 0
        else:
            applied = min(int(thrust), MAX_THRUST)
        self._accept(now_s, applied, (roll, pitch, yawrate))

    def stop_setpoint(self, now_s: float) -> None:
        """The generic commander's stop: a fresh setpoint with the motors off."""
        self.setpoint_count += 1
        if not self.locked:
            self._accept(now_s, 0, (0.0, 0.0, 0.0))

    def unsupported_setpoint(self, now_s: float, kind: int) -> None:
        """A generic setpoint type an altitude plant cannot follow: counted, acts as stop."""
        self.unsupported_setpoint_count += 1
        self.note(now_s, f"generic setpoint type {kind} is not modelled: motors off")
        self.stop_setpoint(now_s)

    def _accept(self, now_s: float, thrust: int, attitude: tuple[float, float, float]) -> None:
        self.setpoint_thrust = thrust
        self.attitude = attitude
        self.setpoint_time_s = now_s
        self.priority_disabled = False
        self.watchdog = "ok"

    def notify_setpoint_stop(self, now_s: float, remain_valid_ms: int) -> None:
        """The setpoint stays valid ``remain_valid_ms`` more, and the thrust locks again."""
        if self.setpoint_time_s is not None:
            # The firmware ages the setpoint so that the shutdown timeout falls due in
            # remain_valid_ms. (It also caps the setback at its tick count, to spare an
            # unsigned counter; a float clock needs no cap, and with it a vehicle booted
            # under 2 s ago would ignore the stop.)
            self.setpoint_time_s = now_s - (SHUTDOWN_S - remain_valid_ms / 1000.0)
        self.priority_disabled = True
        self.note(now_s, f"notify setpoint stop (valid {remain_valid_ms} ms more)")

    def emergency_stop(self, now_s: float, reason: str = "emergency stop") -> None:
        self.emergency_stopped = True
        self._lock(now_s, reason)

    def feed_emergency_stop_watchdog(self, now_s: float) -> None:
        self.estop_deadline_s = now_s + ESTOP_WATCHDOG_S

    def arm(self, now_s: float, do_arm: bool) -> bool:
        if self.locked:
            return False
        self.armed = bool(do_arm)
        self.note(now_s, "armed" if do_arm else "disarmed")
        return True

    def _lock(self, now_s: float, reason: str) -> None:
        if not self.locked:
            self.locked = True
            self.lock_reason = reason
            self.note(now_s, f"locked: {reason}")
        self.setpoint_thrust = 0

    # -- the watchdogs ------------------------------------------------------------------
    def update(self, now_s: float) -> None:
        if not self.powered:
            return
        if self.estop_deadline_s is not None and now_s > self.estop_deadline_s:
            self.estop_deadline_s = None
            self.emergency_stop(now_s, "emergency-stop watchdog: no keepalive for 1 s")
        if self.setpoint_time_s is None:
            self.watchdog = "none"
            return
        age = now_s - self.setpoint_time_s
        if age > SHUTDOWN_S:
            if self.watchdog != "shutdown":
                if self.flying:
                    self._lock(now_s, "commander watchdog: no setpoint for 2 s while flying")
                self.note(now_s, "commander watchdog: motors off")
                self.watchdog = "shutdown"
                self.setpoint_thrust = 0
                self.priority_disabled = True
        elif age > LEVEL_OUT_S:
            if self.watchdog != "level_out":
                self.note(now_s, "commander watchdog: level out, thrust kept")
            self.watchdog = "level_out"
            self.attitude = (0.0, 0.0, 0.0)
        else:
            self.watchdog = "ok"
