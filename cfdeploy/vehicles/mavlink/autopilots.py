"""What differs between PX4 and ArduPilot, in one place: the profiles, and the modes by name and number.

The mode tables are pymavlink's: ArduCopter's ``mavutil.mode_mapping_acm``
(custom_mode is the mode number) and PX4's ``PX4_CUSTOM_MAIN_MODE_*`` and
``PX4_CUSTOM_SUB_MODE_AUTO_*`` (custom_mode is main << 16 | sub << 24; a PX4
mode is named as PX4 names it, ``OFFBOARD``, ``AUTO.LAND``). docs/mavlink.md,
"PX4 and ArduPilot", has the why of each row of the profiles.
"""

from __future__ import annotations

from dataclasses import dataclass

from cfdeploy.vehicles.mavlink.protocol import mavlink, mavutil

ARDUPILOT = "ArduPilot"
PX4 = "PX4"
AUTOPILOTS = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT, mavlink.MAV_AUTOPILOT_PX4: PX4}

ARDUCOPTER_MODES: dict[int, str] = mavutil.mode_mapping_acm
_ARDUCOPTER_MODE_NUMBERS = {name: number for number, name in ARDUCOPTER_MODES.items()}


def _px4_modes(prefix: str) -> dict[int, str]:
    """number -> name of pymavlink's PX4_CUSTOM_* constants that start with ``prefix``."""
    return {value: name[len(prefix):] for name, value in vars(mavutil).items() if name.startswith(prefix)}


PX4_MAIN_MODES = _px4_modes("PX4_CUSTOM_MAIN_MODE_")  # MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED, RATTITUDE
PX4_AUTO_SUB_MODES = _px4_modes("PX4_CUSTOM_SUB_MODE_AUTO_")  # READY, TAKEOFF, LOITER, MISSION, RTL, LAND, RTGS, FOLLOW_TARGET
PX4_AUTO_SUB_MODES.setdefault(9, "PRECLAND")  # PX4's precision landing, which pymavlink does not name
_PX4_MAIN_NUMBERS = {name: number for number, name in PX4_MAIN_MODES.items()}
_PX4_AUTO_SUB_NUMBERS = {name: number for number, name in PX4_AUTO_SUB_MODES.items()}


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """A PX4 HEARTBEAT's custom_mode as (main mode, sub mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def _px4_custom_mode(mode: str) -> int:
    main_name, _, sub_name = mode.partition(".")
    main, sub = _PX4_MAIN_NUMBERS[main_name], _PX4_AUTO_SUB_NUMBERS[sub_name] if sub_name else 0
    return (main << 16) | (sub << 24)


def mode_name(autopilot: str | None, custom_mode: int) -> str:
    """A HEARTBEAT's custom_mode in words."""
    if autopilot == ARDUPILOT:
        return ARDUCOPTER_MODES.get(custom_mode, f"mode {custom_mode}")
    if autopilot == PX4:
        main, sub = px4_main_sub(custom_mode)
        if main == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO:
            return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, sub)}"
        return PX4_MAIN_MODES.get(main, f"main mode {main}")
    return f"mode {custom_mode}"


@dataclass(frozen=True)
class AutopilotProfile:
    """What differs between the two autopilots, in one place (docs/mavlink.md, "PX4 and ArduPilot")."""

    name: str
    control_mode: str  # the mode thrust control runs in
    land_mode: str
    hover_param: str  # the autopilot's own hover throttle
    timeout_param: str  # how long without a setpoint before its own failsafe
    link_loss_param: str  # its link-loss failsafe: what it does without our heartbeat
    link_loss_land: int  # the value of link_loss_param that lands where it is
    link_loss_timeout_param: str  # how long without our heartbeat before it acts
    required_params: tuple[str, ...]
    optional_params: tuple[str, ...]
    setpoint_loss: str  # what the autopilot does when the setpoints stop, in words

    def failsafes(self, parameters: dict[str, float]) -> str:
        """What its own failsafes do once nothing reaches it, named with their parameters (the values it flies with)."""
        def value(name: str) -> str:
            return f"{parameters[name]:g}" if name in parameters else "?"

        after_setpoints = ("levels and holds altitude (climb rate 0)" if self.name == ARDUPILOT
                           else f"leaves OFFBOARD for COM_OBL_RC_ACT {value('COM_OBL_RC_ACT')}")
        return (f"after {self.timeout_param} {value(self.timeout_param)} s without a setpoint it {after_setpoints}; after "
                f"{self.link_loss_timeout_param} {value(self.link_loss_timeout_param)} s without our heartbeat its link-loss "
                f"failsafe ({self.link_loss_param} {value(self.link_loss_param)}) lands it")

    def custom_mode(self, mode: str) -> int:
        """The HEARTBEAT's custom_mode while in ``mode``."""
        if self.name == ARDUPILOT:
            return _ARDUCOPTER_MODE_NUMBERS[mode]
        return _px4_custom_mode(mode)

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """(param1, param2, param3) of MAV_CMD_DO_SET_MODE that puts the autopilot in ``custom_mode``."""
        if self.name == ARDUPILOT:
            mode_params = float(custom_mode), 0.0
        else:
            main, sub = px4_main_sub(custom_mode)
            mode_params = float(main), float(sub)
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), *mode_params

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE's (param1, param2, param3) for ``mode`` by name."""
        return self.set_mode_params(self.custom_mode(mode))


PROFILES = {
    # FS_GCS_ENABLE 5: always LAND (1, 3, 4, 6 and 7 try RTL, SmartRTL or Brake first: with a GPS, RTL climbs to
    # RTL_ALT and flies home; without one, each falls back to LAND). NAV_DLL_ACT 3: Land mode (2, Return, climbs too).
    ARDUPILOT: AutopilotProfile(
        ARDUPILOT, "GUIDED_NOGPS", "LAND", "MOT_THST_HOVER", "GUID_TIMEOUT", "FS_GCS_ENABLE", 5, "FS_GCS_TIMEOUT",
        ("GUID_OPTIONS", "MOT_THST_HOVER", "GUID_TIMEOUT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT"), ("DISARM_DELAY",),
        "after GUID_TIMEOUT without a setpoint it levels and holds altitude (climb rate 0)",
    ),
    PX4: AutopilotProfile(
        PX4, "OFFBOARD", "AUTO.LAND", "MPC_THR_HOVER", "COM_OF_LOSS_T", "NAV_DLL_ACT", 3, "COM_DL_LOSS_T",
        ("MPC_THR_HOVER", "COM_OF_LOSS_T", "NAV_DLL_ACT", "COM_DL_LOSS_T"), ("COM_OBL_RC_ACT", "COM_DISARM_LAND"),
        "after COM_OF_LOSS_T without a setpoint it leaves OFFBOARD for its offboard-loss action (COM_OBL_RC_ACT)",
    ),
}
