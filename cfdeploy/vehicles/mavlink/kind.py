"""A MAVLink multirotor (PX4 or ArduPilot) as a kind of vehicle: its calibration, thrust law and backend (docs/mavlink.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cfdeploy.safety import ThrustCalibration
from cfdeploy.vehicles.vehicle import MAVLINK, FlightBackend, VehicleKind

# fly's --connect-timeout for a MAVLink vehicle: an ArduPilot sends no altitude until its EKF origin is set, which
# takes SITL about 40 s after boot (a real one with a GPS, until its fix); the wait says what it waits for.
CONNECT_TIMEOUT_S = 60.0


def _mavlink() -> Any:
    import cfdeploy.vehicles.mavlink as mavlink  # pymavlink only where a MAVLink vehicle flies

    return mavlink


class MavlinkVehicle(VehicleKind):
    """``mavlink:<pymavlink connection string>``; thrust as normalised throttle, the policy's thrust scaled to the mass."""

    name = MAVLINK
    command_unit = "throttle"
    default_connect_timeout_s = CONNECT_TIMEOUT_S
    # ArduPilot in GUIDED_NOGPS keeps a vehicle on the floor for about 2 s after the throttle rises (MOT_SPOOL_TIME's
    # spool-up, then its land detector); PX4's spool-up is shorter. The longer, so a ramp never runs ahead of either.
    liftoff_spool_s = 2.0
    vbat_unit = "V/cell"

    @property
    def default_calibration(self) -> Path:  # type: ignore[override]
        return Path(_mavlink().DEFAULT_CALIBRATION)

    def check_uri(self, uri: str) -> str:
        return _mavlink().check_connection_string(uri)

    def load_calibration(self, path: Path) -> Any:
        return _mavlink().load_mavlink_calibration(path)

    def thrust_calibration(self, vehicle: Any) -> ThrustCalibration:
        return vehicle.thrust_calibration()

    def thrust_scale(self, vehicle: Any, trained_mass_kg: float) -> float:
        # The same commanded acceleration, so the same policy: every newton of the policy's becomes `scale` newtons.
        return float(vehicle.mass_kg) / trained_mass_kg

    def manifest_sections(self, vehicle: Any, calibration_path: Path, thrust_scale: float, trained_mass_kg: float) -> dict[str, Any]:
        return {
            "calibration": {"file": str(calibration_path), "name": vehicle.name, **vehicle.numbers(),
                            "trained_mass_kg": trained_mass_kg, "thrust_scale": thrust_scale},
            "thrust_law": (
                "total thrust = hover_thrust_n + thrust_scale x the policy's action (N), thrust_scale = mass_kg / trained_mass_kg "
                "(the same commanded acceleration); throttle linear through (0 N, 0), (hover_thrust_n, hover_throttle), "
                "(max_thrust_n, 1), clipped to [0, 1]"
            ),
        }

    def backend(self, uri: str, vehicle: Any, clock: Any, config: Any, limits: Any, rate_hz: float) -> FlightBackend:
        return _mavlink().MavlinkBackend(uri, vehicle, clock, connect_timeout_s=config.connect_timeout_s, rate_hz=rate_hz,
                                         watchdog_s=limits.stale_telemetry_s)


VEHICLE = MavlinkVehicle()
