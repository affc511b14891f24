"""Where the tests find the repository's own files: the root, the shipped models, the real flight's log."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "trained_models"  # one folder per plant: MODELS / "crazyflie" / "td3.onnx"
REAL_FLIGHT = ROOT / "tests" / "data" / "flights" / "td3_real_flight_1m.csv"  # a real Crazyflie flight nobody here wrote
