"""Run-time assurance: a learned policy flies under a monitor that hands the vehicle to a trusted controller before it
leaves its envelope, and back (the Simplex architecture; docs/safety.md, "Run-time assurance").

``prediction`` is the monitor's model and its forward prediction of the recovery; ``switch`` decides each tick who
flies and records every hand-over; ``setup`` makes both from what a run has (the plant, the calibration, the limits).
The loop (``cfdeploy.runtime.loop.run_ticks``) calls ``Assurance.step`` in place of the policy, in simulation and in
flight alike.
"""
