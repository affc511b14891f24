"""Controllers behind one contract (``Controller``): the LQI baseline here, learned policies through ONNX."""

from cfdeploy.controllers.base import Controller
from cfdeploy.controllers.lqi import LqiController, design_lqi

__all__ = ["Controller", "LqiController", "design_lqi"]
