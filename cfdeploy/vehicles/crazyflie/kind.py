"""The Crazyflie as a kind of vehicle: its URIs, calibration, thrust law and backend, for ``cfdeploy fly``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cfdeploy.runtime.card import ModelCard
from cfdeploy.runtime.errors import BadInput
from cfdeploy.safety import DeadManEnvelope, ThrustCalibration, crazyflie_dead_man_envelope, crazyflie_thrust_calibration
from cfdeploy.vehicles.crazyflie.backend import CrazyflieBackend
from cfdeploy.vehicles.crazyflie.reboot import power_cycle
from cfdeploy.vehicles.crazyflie.uri import check_uri
from cfdeploy.vehicles.vehicle import CRAZYFLIE, FlightBackend, VehicleKind
from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION, CrazyflieCalibration, load_calibration

_PYMAVLINK_PREFIXES = ("udpin:", "udpout:", "udpbcast:", "tcp:", "tcpin:", "serial:")
LOG_PERIOD_MS = 10  # the firmware streams a log block at most every 10 ms


class CrazyflieVehicle(VehicleKind):
    """A Crazyflie through cflib (``radio://``, or ``udp://`` for the virtual one); thrust in firmware command units."""

    name = CRAZYFLIE
    command_unit = "units"
    vbat_unit = "V"
    default_calibration = DEFAULT_CALIBRATION

    def check_uri(self, uri: str) -> str:
        try:
            return check_uri(uri)
        except BadInput as exc:
            text = str(uri).strip()
            if text.startswith(_PYMAVLINK_PREFIXES) and "://" not in text:
                raise BadInput(f"--uri {text!r}: a MAVLink connection starts with mavlink: (mavlink:{text})") from None
            if "not a Crazyflie URI" in str(exc):
                raise BadInput(f"{exc}, or mavlink:CONNECTION for a MAVLink vehicle (e.g. mavlink:udpin:127.0.0.1:14550)") from None
            raise

    def check_controller(self, card: ModelCard, model_name: str) -> None:
        period_ms = card.period_s * 1000.0
        if abs(period_ms - round(period_ms / LOG_PERIOD_MS) * LOG_PERIOD_MS) > 1e-6 or round(period_ms) < LOG_PERIOD_MS:
            raise BadInput(f"{model_name}: its control period {card.period_s:g} s is not a multiple of the Crazyflie's 10 ms log period")

    def load_calibration(self, path: Path) -> CrazyflieCalibration:
        return load_calibration(path)

    def thrust_calibration(self, vehicle: CrazyflieCalibration) -> ThrustCalibration:
        return crazyflie_thrust_calibration(vehicle)

    def dead_man_envelope(self, vehicle: CrazyflieCalibration, config: Any, limits: Any, rate_hz: float) -> DeadManEnvelope:
        """The firmware keeps the last thrust until the keepalive's watchdog (1 s) or, without it, the commander's (2 s) cuts."""
        return crazyflie_dead_man_envelope(vehicle, keepalive=config.keepalive, round_trip_s=limits.max_round_trip_periods / rate_hz)

    def locked_at_connect(self, backend: CrazyflieBackend) -> str | None:
        return backend.locked()

    def locks_after_flight(self, backend: CrazyflieBackend, config: Any) -> bool:
        """The keepalive, once fed, locks the firmware 1 s after the last one; an emergency stop locks it at once."""
        return backend.keepalive_fed or backend.emergency_stopped

    def reboot(self, uri: str, why: str, now_s: float | None = None) -> dict[str, Any]:
        return power_cycle(uri, why, now_s)

    def manifest_sections(self, vehicle: CrazyflieCalibration, calibration_path: Path, thrust_scale: float,
                          trained_mass_kg: float) -> dict[str, Any]:
        return {
            "calibration": {"file": str(calibration_path), **vehicle.numbers(), "name": vehicle.name,
                            "hover_cmd": vehicle.hover_cmd(), "newtons_per_cmd": vehicle.newtons_per_cmd},
            "thrust_law": "total thrust = hover_thrust_n + the policy's action (N); command = total / newtons_per_cmd, clipped to [0, 60000]",
        }

    def backend(self, uri: str, vehicle: CrazyflieCalibration, clock: Any, config: Any, limits: Any, rate_hz: float) -> FlightBackend:
        return CrazyflieBackend(
            uri, vehicle.newtons_per_cmd, clock, connect_timeout_s=config.connect_timeout_s,
            log_period_ms=int(round(1000.0 / rate_hz)), watchdog_s=limits.stale_telemetry_s, keepalive=config.keepalive,
            max_round_trip_s=limits.max_round_trip_periods / rate_hz,
        )


VEHICLE = CrazyflieVehicle()
