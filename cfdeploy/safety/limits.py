"""The limits of the safety layer: every threshold with the reason it is what it is, and the thrust calibration.

``SafetyLimits`` holds the thresholds the conditions compare against (units
in the names, the reason in each field's metadata: docs/safety.md renders
them as a table); ``ThrustCalibration`` holds what the machine needs of the
vehicle (hover and maximum thrust, the backend's command unit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from cfdeploy.runtime.errors import BadInput

G0_M_S2 = 9.81  # the mass the landing controller uses is hover_thrust_n / G0_M_S2


def _limit(default: float | int, why: str) -> Any:
    return field(default=default, metadata={"why": why})


@dataclass(frozen=True)
class SafetyLimits:
    """Every threshold of the safety layer, units in the names. ``why`` of each is in its metadata.

    Defaults are for a Crazyflie 2.1+ (29 g, docs/crazyflie.md)
    flying the study's profiles (references 0 to 1 m) indoors.
    """

    # preflight
    stale_telemetry_s: float = _limit(
        0.1,
        "Telemetry streams at 100 Hz: 100 ms is ten missed samples, never jitter; the failsafe is "
        "due within 150 ms of the last packet, which this leaves one 10 ms tick and the link's latency.",
    )
    min_preflight_battery_v: float = _limit(
        3.7,
        "Unloaded LiPo: 4.2 V full, about 3.7 V nominal. The default calibration sags about 0.3 V at hover, "
        "so a start under 3.7 V would meet the in-flight limit (3.3 V loaded) within a few minutes.",
    )
    min_rest_z_m: float = _limit(-0.05, "At rest the estimate reads about 0; 5 cm under the floor is more than its noise (2 mm).")
    max_rest_z_m: float = _limit(0.3, "Allows a low stand; higher at rest means the estimator has not converged or the vehicle is elsewhere.")
    max_rest_abs_vz_m_s: float = _limit(0.1, "A vehicle at rest; ten times the estimate's vz noise (10 mm/s).")
    max_var_z_m2: float = _limit(
        1e-3, "Bitcraze's wait-for-the-estimator examples call a Kalman variance within 0.001 converged."
    )
    # in flight
    max_z_m: float = _limit(2.0, "The geofence: above the profiles' 1 m top level with room for overshoot, under an indoor ceiling.")
    min_z_m: float = _limit(
        -0.1,
        "An estimate this far under the floor is a broken estimator: no landing can tell when it touches down, and "
        "the policy would climb chasing the error.",
    )
    ceiling_z_m: float = _limit(
        2.5,
        "A landing that cannot stop a climb is a flyaway: cut. 0.5 m over max_z_m is more than a 1.5 m/s climb "
        "coasts after thrust goes to zero (v^2 / 2g = 0.11 m).",
    )
    max_impact_m_s: float = _limit(
        6.3,
        "The dead-man envelope's bound on the speed at the floor after a dying host's last command: the free fall from "
        "the geofence's top (max_z_m, sqrt(2 g 2 m) = 6.26 m/s), so a host that dies anywhere inside the geofence leaves "
        "the vehicle no worse than its own height does (a host killed mid-climb, before the envelope, left it to hit the floor at 6.7 m/s).",
    )
    max_round_trip_periods: float = _limit(
        3.0,
        "The slowest link a flight accepts, in control periods (30 ms at 100 Hz; preflight measures it): a policy acting "
        "on state a few periods old, and commanding a vehicle a few periods later, oscillates (50 ms each way threw the "
        "shipped TD3 into its vertical-speed failsafe), and the dead-man envelope counts the state's way up and the "
        "command's way down as this long.",
    )
    max_abs_vz_m_s: float = _limit(
        2.0,
        "Over what any normal flight reaches: the shipped TD3 dives at 1.43 to 1.48 m/s on the multistep profile's "
        "0.5 m steps (benchmarks/fifty_flights.py), so the 1.5 m/s of before sat two or three noise sigmas (10 mm/s) "
        "over a normal peak and ended a normal flight in a failsafe now and then; full thrust (5.4 m/s^2 over the "
        "default calibration's weight) stops 2 m/s within 0.4 m.",
    )
    max_thrust_rate_n_s: float = _limit(
        5.0,
        "About the rotors' own fastest change (0.44 N over a 0.08 s lag): it costs the vehicle nothing, "
        "but stops a chattering command from slamming the motors tick to tick.",
    )
    max_overruns: int = _limit(
        10, "More than ten missed 10 ms ticks within overrun_window_s: 0.1 s without a decision, the budget of stale telemetry."
    )
    overrun_window_s: float = _limit(
        1.0, "Overruns count over the last second, not the whole flight: a host that stalls now and then over a long "
        "flight is not failing; one that misses a tenth of its decisions within a second is."
    )
    max_host_stall_s: float = _limit(
        1.0,
        "A host that did not run for longer (stopped, starved) comes back to a vehicle its keepalive's watchdog has cut "
        "1 s after the last keepalive: nothing is left to land, so emergency stop, and say so. Shorter stalls are "
        "overruns (a failsafe landing). Without the keepalive the vehicle holds its last thrust for 2 s: it is cut here.",
    )
    min_battery_v: float = _limit(3.3, "A Crazyflie lands near 3.3 V loaded (docs/crazyflie.md).")
    low_battery_hold_s: float = _limit(
        0.5, "Thrust transients sag the loaded voltage for tens of ms; a flat battery stays low. 0.5 s tells them apart."
    )
    # a telemetry gap
    max_uplink_silence_s: float = _limit(
        0.05,
        "While the telemetry is missing, the vehicle counts as hearing us only if it answered within this long (a radio "
        "acknowledgement, or any packet; the backend probes it every control period once the telemetry is 30 ms old, and "
        "a live link answers within a round trip): half stale_telemetry_s, so a link silent both ways is still cut at "
        "stale_telemetry_s, as before, and a hold whose link then goes is cut within this.",
    )
    gap_hold_s: float = _limit(
        0.5,
        "How long a hold waits for the telemetry before it descends blind: a radio's bursts of loss (interference, a "
        "USB hiccup, a host pause) last tens to a few hundred ms, and dead reckoning from the last sample drifts with "
        "the square of the time (a 2 % hover-thrust error: 2.5 cm and 0.12 m/s after the 0.6 s of gap this allows).",
    )
    blind_error_m: float = _limit(
        0.10,
        "How far above its dead-reckoned altitude a vehicle may be by the end of a blind descent (open loop: the "
        "descent's start from rest and a 1 % thrust error alone put it 5 to 10 cm off in 3 s). The descent counts "
        "ground effect as if the vehicle were this much higher, so a vehicle that lags its estimate is not pushed onto "
        "the floor by a thrust made for the cushion under the estimate, and it cuts the motors this much later.",
    )
    blind_letdown_per_s: float = _limit(
        0.2,
        "How fast a blind descent's thrust may fall, as a share of the hover per second: a vehicle that reached its "
        "ground-effect cushion before its estimate floats there, an undamped spring; let down as fast as the thrust made "
        "for the estimate falls through the cushion, it hit the floor at 0.4 to 0.7 m/s, let down at this it follows "
        "its float height down at under 0.1 m/s (and one that meets the cushion at the estimate is slowed by it).",
    )
    blind_overshoot_m: float = _limit(
        0.05,
        "A blind descent cuts the motors once the dead-reckoned altitude is this far under the floor, beyond "
        "blind_error_m (0.5 s more in all at landing_rate_m_s): an estimate that ran ahead of the vehicle by up to "
        "blind_error_m still finds it on the floor, and a vehicle already down rests there meanwhile on a thrust under "
        "its weight.",
    )
    # phases
    arm_s: float = _limit(
        0.1,
        "The legacy setpoint stays locked until a zero-thrust setpoint arrives: ten of them at 100 Hz, so one lost "
        "packet does not leave it locked.",
    )
    liftoff_thrust_start: float = _limit(
        0.3,
        "LIFTOFF's thrust ramp starts at this fraction of the calibration's hover: under what lifts any vehicle the tool "
        "flies, a light one in its ground cushion included (a vehicle 30 % under the calibration, +100 % thrust on the "
        "floor, lifts at 0.35).",
    )
    liftoff_thrust_rate: float = _limit(
        0.5,
        "LIFTOFF's thrust rises by this fraction of the calibration's hover per second: to the hover in 1.4 s, to a Crazyflie's "
        "full thrust (1.55 hovers) in 2.5 s; slow enough that the thrust gained while the lift-off is being seen (the lag, "
        "the estimate's delay, liftoff_hold_s) is a few percent of hover, and the hover estimate corrects for it anyway.",
    )
    liftoff_spool_s: float = _limit(
        0.0,
        "How long LIFTOFF's ramp holds at its start before it rises: a vehicle whose autopilot spools its motors up and "
        "holds it down with its land detector for a while after the throttle rises (a MAVLink vehicle: 2 s, set by its "
        "kind) would otherwise see the ramp far above its hover before it moves. A Crazyflie's motors answer at once: 0.",
    )
    liftoff_vz_m_s: float = _limit(
        0.05, "Lift-off needs the estimate rising faster than this (five sigma of its 10 mm/s noise) besides liftoff_z_m up."
    )
    liftoff_hold_s: float = _limit(
        0.04, "Both lift-off conditions must hold this long (four samples at 100 Hz), so one noisy sample is not a lift-off."
    )
    liftoff_timeout_s: float = _limit(
        1.0,
        "How long LIFTOFF holds the take-off's thrust limit (the calibration's max_thrust_n) without a lift-off before it "
        "gives up: motors off, no flight. The motors are at full command by then: a battery too flat or a vehicle too "
        "heavy does not lift in another second.",
    )
    max_hover_error: float = _limit(
        0.1,
        "The dead-man envelope trusts a hover found over the calibration's only as far as this fraction over the highest "
        "thrust the vehicle sat on the floor with (a bound that holds whatever the ground effect): an estimate gone wrong "
        "high cannot make the envelope think the vehicle weaker than that.",
    )
    hover_track_s: float = _limit(
        5.0,
        "In FLYING the hover follows the vehicle with this time constant, measured as the take-off measured it (over the "
        "last 2 s of flight): a battery sags the real Crazyflie's hover by 4 % over 15 s, which a policy's integral "
        "makes up only slowly. Five times slower than a step settles, so it follows the battery, not the steps; 0 keeps "
        "the take-off's hover for the whole flight.",
    )
    takeoff_rate_m_s: float = _limit(
        0.25, "The reference ramps to the first level (0.5 m in 2 s) instead of stepping a policy trained near hover from the floor."
    )
    takeoff_reach_m: float = _limit(
        0.05,
        "TAKEOFF ends only with the vehicle this close to the first level (10 % of the study's 0.5 m step), measured, "
        "not when the reference ramp ends.",
    )
    takeoff_reach_timeout_s: float = _limit(
        5.0,
        "A take-off whose vehicle has not reached the first level this long after its ramp ended (a normal one is there "
        "within about 1 s) is landed: the policy cannot fly this vehicle.",
    )
    max_tracking_error_m: float = _limit(
        0.3,
        "Tracking worse than this for max_tracking_error_s is a flight that does not follow its profile (the study's steps "
        "are 0.5 m; a flying policy is within this of its reference about a second after each step).",
    )
    max_tracking_error_s: float = _limit(
        5.0,
        "How long the tracking error may stay over max_tracking_error_m in FLYING before the flight is landed as not "
        "following (a normal step settles within 4 s, the flight targets'): longer is a vehicle stuck or a policy lost.",
    )
    landing_rate_m_s: float = _limit(0.3, "1 m in about 3.3 s; touching down at 0.3 m/s is gentle for the frame.")
    landing_omega_rad_s: float = _limit(
        3.0,
        "The landing controller is a critically damped PD on z (gains omega^2 and 2 omega), well under the rotor "
        "lag (1 / 0.08 s = 12.5 rad/s) and the estimate's 15 to 40 ms delay, so neither costs it much phase.",
    )
    max_touchdown_m_s: float = _limit(
        0.5,
        "The landing's speed bound at the floor: whatever the link does, it never lets the descent outrun the speed from "
        "which landing_brake_m_s2, applied as late as the state is old, still brakes to this at the floor (the nominal "
        "descent is 0.3 m/s; failsafe landings on a slow link, before this bound, hit at 1.5 to 1.9 m/s).",
    )
    landing_brake_m_s2: float = _limit(
        3.0,
        "The deceleration the landing's speed bound counts on: about 60 % of what full thrust gives the default "
        "calibration (5.3 m/s^2), the rest left to the dead-man envelope, the thrust lag and a sagging battery.",
    )
    flare_z_m: float = _limit(
        0.06,
        "Under this the landing's thrust only goes down: the ground cushion (+17 % thrust at 5 cm, +27 % at 4 cm) brakes "
        "the last centimetres by itself, and a brake on a late estimate threw the vehicle back up off it, over and over "
        "(a 50 ms link: bounces to 15 cm, back on the floor at 1.2 m/s).",
    )
    liftoff_z_m: float = _limit(
        0.03,
        "The vehicle has lifted off once its estimate is this far over where LIFTOFF began (and rising): over the "
        "estimate's noise and the ground cushion's few cm of float; until then the take-off's thrust ramp, not the "
        "policy, flies it, so nothing winds up while a real autopilot's spool-up and land detector hold it down.",
    )
    touchdown_z_m: float = _limit(
        0.015,
        "On the floor the estimate reads about 0; motors go off only under 1.5 cm, never in the air: a cut from there "
        "drops the vehicle at most 0.54 m/s in free fall, about 0.3 m/s with the rotors' lag (cut under 3 cm, it had been "
        "hovering on the ground cushion and fell at 0.5 m/s).",
    )
    touchdown_vz_m_s: float = _limit(
        0.05,
        "At rest |vz| is noise (10 mm/s, so 5 sigma); descending it is the landing rate (0.3 m/s), and a vehicle still "
        "bobbing on the ground cushion (+-0.1 m/s) is not down: cut there, it drops from the crest.",
    )
    touchdown_hold_s: float = _limit(
        0.1,
        "The touchdown condition must hold this long: longer than the state's age on a slow link (the estimate's 25 ms "
        "and the round trip), so a bounce on the ground cushion, seen late at its lowest, is not taken for the floor "
        "(on a 50 ms link the motors were cut 8 cm up, rising, and the vehicle fell from 15 cm at 1.5 m/s).",
    )
    landing_timeout_margin_s: float = _limit(
        3.0,
        "After the expected descent (start height / landing rate) plus this margin, touchdown needs z under "
        "touchdown_z_m only: noise or the ground cushion can keep |vz| up while the vehicle sits on the floor. "
        "The z condition is never dropped.",
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BadInput(f"safety limits: {f.name} must be a finite number, not {value!r}")
            if f.name not in ("min_rest_z_m", "min_z_m") and value < 0:
                raise BadInput(f"safety limits: {f.name} must be >= 0, not {value!r}")
        for name in ("takeoff_rate_m_s", "liftoff_thrust_rate", "liftoff_thrust_start", "takeoff_reach_m", "max_tracking_error_m",
                     "landing_rate_m_s", "blind_letdown_per_s", "landing_omega_rad_s", "stale_telemetry_s", "touchdown_z_m",
                     "max_round_trip_periods", "max_touchdown_m_s", "landing_brake_m_s2", "max_uplink_silence_s"):
            if getattr(self, name) <= 0:
                raise BadInput(f"safety limits: {name} must be > 0")
        if not self.min_z_m < self.touchdown_z_m < self.max_z_m < self.ceiling_z_m:
            raise BadInput("safety limits: need min_z_m < touchdown_z_m < max_z_m < ceiling_z_m")
        if not self.min_rest_z_m < self.max_rest_z_m:
            raise BadInput("safety limits: need min_rest_z_m < max_rest_z_m")


@dataclass(frozen=True)
class ThrustCalibration:
    """What the safety layer needs from the vehicle's calibration (total thrust, newtons).

    ``newtons_per_unit`` is the slope of the backend's command unit (a
    Crazyflie: N per thrust cmd; MAVLink: N per normalised thrust 1.0); the
    machine never uses it, the backend does (``units``), and preflight checks
    that it is there.
    """

    hover_thrust_n: float  # holds the vehicle out of ground effect
    max_thrust_n: float  # the most the vehicle may be commanded (a Crazyflie: the firmware's 60000 clip)
    newtons_per_unit: float
    min_thrust_n: float = 0.0
    name: str = ""
    state_delay_s: float = 0.0  # how old the vehicle's state estimate already is when it is sent (its estimator's delay)
    command_delay_s: float = 0.0  # how long a command takes to act on the rotors besides their lag (where calibrated)

    def problems(self) -> list[str]:
        """What is missing or wrong, in words (empty when usable)."""
        out = []
        for name in ("hover_thrust_n", "max_thrust_n", "newtons_per_unit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                out.append(f"{name} must be a positive number, not {value!r}")
        if not out and not 0.0 <= self.min_thrust_n < self.hover_thrust_n < self.max_thrust_n:
            out.append(
                f"need 0 <= min_thrust_n < hover_thrust_n < max_thrust_n, got {self.min_thrust_n:g}, "
                f"{self.hover_thrust_n:g}, {self.max_thrust_n:g} N"
            )
        return out

    @property
    def mass_kg(self) -> float:
        return self.hover_thrust_n / G0_M_S2

    def units(self, thrust_n: float) -> float:
        """``thrust_n`` in the backend's command unit."""
        return thrust_n / self.newtons_per_unit


def crazyflie_thrust_calibration(vehicle: Any, max_cmd: float = 60000.0) -> ThrustCalibration:
    """From a vehicle calibration with ``weight_n``, ``newtons_per_cmd`` and ``name``
    (``sim.plants.crazyflie_calibration.CrazyflieCalibration``); ``max_cmd`` is the firmware's clip."""
    per_cmd = float(vehicle.newtons_per_cmd)
    return ThrustCalibration(
        hover_thrust_n=float(vehicle.weight_n), max_thrust_n=max_cmd * per_cmd, newtons_per_unit=per_cmd, name=str(vehicle.name),
        state_delay_s=float(getattr(vehicle, "estimate_delay_s", 0.0)),
        command_delay_s=float(getattr(vehicle, "command_delay_s", 0.0) or 0.0),
    )
