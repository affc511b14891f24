"""cfdeploy: run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them."""

__version__ = "0.1.0"
