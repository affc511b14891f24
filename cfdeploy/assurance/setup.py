"""Putting a policy under run-time assurance: the recovery controller, the model, the envelope, from what a run has.

``recovery_controller`` makes the recovery from what the user gave: ``lqi``
(the plant's LQI, designed here with python-control on the same plant: the
Crazyflie's on its flight weights, as the shipped lqi.onnx) or a carded
controller file for the same plant whose action is linear in its observation
(the monitor predicts it). ``assure`` builds the ``Assurance``: the plant's
linear model in the policy's units; from the vehicle's calibration where
there is one, the rotors' lag, the command's and estimate's delays and the
bias (its hover's uncertainty, at least 2 % of the weight); the thrust the
vehicle has about its hover; the envelope from the safety limits (the
geofence, the speed bound); and in flight the dead-man envelope's cap.
"""

from __future__ import annotations

import math
from pathlib import Path

from cfdeploy.assurance.prediction import Predictor
from cfdeploy.assurance.switch import Assurance, MonitorSettings
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.safety.limits import G0_M_S2
from sim.plants import make_plant
from sim.plants.base import PlantSpec

# A vehicle whose calibration names no lag (a MAVLink autopilot's: its motors, its estimator's and the link's delays)
VEHICLE_LAG_S, VEHICLE_DELAY_S = 0.1, 0.05
CAP_BISECTIONS = 5  # the dead-man cap to 1/32 of the thrust range (14 mN on a Crazyflie, taken low): no finer needed
BIAS_SHARE_MIN = 0.02  # the input bias the monitor allows for, at least: 2 % of the weight (a hover's uncertainty)
# The plants the monitor is built for: its 1.5 s horizon and its band are the Crazyflie's altitude loop's (a plant
# of slower time scale, or one whose recovery undershoots by design, the non-minimum-phase one, needs its own).
ASSURED_PLANTS = ("crazyflie",)


def recovery_controller(name: str, spec: PlantSpec) -> Controller:
    """The recovery controller ``name`` (``lqi`` or a controller file) for ``spec``'s plant; BadInput otherwise."""
    if spec.name not in ASSURED_PLANTS:
        raise BadInput(f"--recovery: run-time assurance is built for the Crazyflie's altitude loop (its envelope, horizon "
                       f"and vehicle model); the {spec.name} plant has none yet")
    if name == "lqi":  # the Crazyflie's flight LQI (its study weights' one is unfit to fly: docs/study.md)
        from cfdeploy.controllers.lqi import design_lqi
        from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R

        return design_lqi(make_plant(spec.name), list(FLIGHT_Q), FLIGHT_R, weights="flight")
    path = Path(name)
    if path.suffix != ".onnx" and not path.exists():
        raise BadInput(f"--recovery {name}: not a recovery controller (lqi, or a controller's .onnx file)")
    from cfdeploy.controllers.load import load_policy, open_model

    opened = open_model(path)
    if opened.card.plant != spec.name:
        raise BadInput(f"--recovery {name}: a controller for the {opened.card.plant} plant, not the {spec.name}")
    controller = load_policy(opened, spec, plan=False)
    if controller.linear_gain() is None:
        raise BadInput(f"--recovery {name}: its action is not linear in its observation, and the monitor predicts only a "
                       "linear recovery (an LQI's card and graph)")
    return controller


def assure(policy: Controller, builder: ObservationBuilder, recovery: Controller, spec: PlantSpec, period_s: float,
           calibration=None, limits=None, latch: bool = False, thrust=None, thrust_scale: float = 1.0,
           floor_z_m: float | None = None, envelope=None) -> Assurance:
    """``policy`` under the monitor, ``recovery`` ready (the module's docstring says what it is made of).

    calibration : the vehicle's (``CrazyflieCalibration``, ``MavlinkCalibration``) where the run flies one: the
        input lag, delay and bias.
    limits : the flight's ``SafetyLimits`` (the Crazyflie): the geofence and the speed bound of the envelope, the
        thrust-rate limit (in the policy's units: unscaled).
    thrust, thrust_scale : the vehicle's ``ThrustCalibration`` and the scale from the policy's newtons to its own:
        the thrust it really has about its hover bounds the recovery's command in the prediction (a Crazyflie 2.1+
        has 0.1 N over its hover, where the policy's action goes to 0.2).
    floor_z_m : where the vehicle rests (default with ``limits``: 0, a flight's floor; else none).
    envelope : a flight's ``DeadManEnvelope`` (with ``thrust`` and ``limits``): the most thrust the safety layer lets
        the command have in the state it is in (``dead_man_cap``) bounds the recovery's command in the prediction.
    """
    if recovery.card.plant != spec.name:
        raise BadInput(f"the recovery controller is for the {recovery.card.plant} plant, not the {spec.name}")
    plant = make_plant(spec.name)
    model = plant.unwrapped.linearize()
    weight = _weight_in_policy_units(plant, spec)
    lag_s, delay_s, bias_share = 0.0, 0.0, BIAS_SHARE_MIN
    if calibration is not None:
        lag_s = float(getattr(calibration, "thrust_tau_s", VEHICLE_LAG_S))
        delay_s = float(getattr(calibration, "command_delay_s", 0.0)) + float(getattr(calibration, "estimate_delay_s", VEHICLE_DELAY_S))
        hover_sd = getattr(calibration, "hover_cmd_sd", 0.0)
        hover_cmd = calibration.hover_cmd() if hasattr(calibration, "hover_cmd") else math.nan
        if hover_sd > 0.0 and math.isfinite(hover_cmd) and hover_cmd > 0.0:
            bias_share = max(bias_share, 2.0 * hover_sd / hover_cmd)  # (two sigma of the hover: a force share)
    # The geofence's top and speed bound (its floor is the floor: the band bounds the low side).
    high, max_speed = (limits.max_z_m, limits.max_abs_vz_m_s) if limits is not None else (math.inf, None)
    floor = floor_z_m if floor_z_m is not None else (0.0 if limits is not None else -math.inf)
    settings = MonitorSettings(
        floor=floor, high=high, max_speed=max_speed,
        bias=bias_share * weight, lag_s=lag_s, delay_s=delay_s, deadline_s=0.8 * period_s,
        max_rate_per_s=limits.max_thrust_rate_n_s if limits is not None else math.inf, latch=latch,
    )
    gain = recovery.linear_gain()
    if gain is None:
        raise BadInput("the recovery controller's action is not linear in its observation: the monitor cannot predict it")
    low, high = recovery.card.action.low, recovery.card.action.high
    if thrust is not None:
        low = max(low, (thrust.min_thrust_n - thrust.hover_thrust_n) / thrust_scale)
        high = min(high, (thrust.max_thrust_n - thrust.hover_thrust_n) / thrust_scale)
    predictor = Predictor(model, gain, recovery.card.observations, low, high,
                          settings.lag_s, settings.bias, period_s, settings.horizon_s, settings.step_s,
                          delay_s=settings.delay_s, max_rate_per_s=settings.max_rate_per_s)
    cap = dead_man_cap(envelope, thrust, limits, thrust_scale) if envelope is not None and thrust is not None and limits else None
    return Assurance(policy, builder, recovery, predictor, settings, tuple(spec.states), builder.output, period_s, cap)


def dead_man_cap(envelope, thrust, limits, thrust_scale: float):
    """(state, rotor) -> the most the command can get now, in the policy's units: what the flight's dead-man envelope
    lets through (``SafetyMachine``'s ``dead_man_envelope`` row: the thrust whose worst-case apex, were the host to die
    now, stays under the envelope's top; the hover where not even the least would)."""
    top = envelope.top_m(limits.ceiling_z_m, limits.max_impact_m_s)
    hover, lo_n, hi_n = thrust.hover_thrust_n, thrust.min_thrust_n, thrust.max_thrust_n

    def cap(x: list[float], rotor_u: float) -> float:
        z, vz, rotor = x[0], x[1], hover + rotor_u * thrust_scale
        if envelope.apex_m(z, vz, rotor, hi_n) <= top:
            return (hi_n - hover) / thrust_scale
        if envelope.apex_m(z, vz, rotor, lo_n) > top:
            return 0.0  # (the machine then allows no more than the hover)
        lo, hi = lo_n, hi_n
        for _ in range(CAP_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if envelope.apex_m(z, vz, rotor, mid) <= top else (lo, mid)
        return (lo - hover) / thrust_scale

    return cap


def _weight_in_policy_units(plant, spec: PlantSpec) -> float:
    """What the input's bias is a share of: the vehicle's weight (N), in the policy's units (the trained plant's)."""
    return float(plant.params.m) * G0_M_S2
