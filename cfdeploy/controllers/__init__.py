"""Controllers behind one contract (``cfdeploy.runtime.controller.Controller``).

The LQI baseline, learned policies through ONNX, the TD-MPC2 planner, and the one function that loads any
of them (``load``).
"""
