"""What the whole test suite shares: the markers' rule, and where the tests and their shared helpers live.

The tests are grouped as the code is, a folder per layer, each file in the
folder of the layer it exercises (docs/architecture.md, "The tests"):
``sim/``, ``runtime/``, ``safety/``, ``vehicles/``, ``training/``, ``study/``,
``reporting/`` (what a run measures and keeps) and ``cli/`` (the command line
as a user meets it). Every test file's name is unique in the whole tree, so
pytest's default import mode never mixes up two modules of one name.

Markers (registered in pyproject.toml, so a misspelt one is an error):

- ``realtime``: runs against the wall clock (real-time UDP flights with the
  virtual vehicles, subprocess flights, real-time loops);
- ``train``: trains a policy (short smoke trainings: stable-baselines3, TD-MPC2);
- ``slow``: takes over about 1 s, its share of a module's shared run included.

``realtime`` and ``train`` imply ``slow`` (the hook below), so ``pytest -m "not slow"``
is the quick run and leaves all three out; plain ``pytest`` runs everything.

The helpers are plain modules beside this file (pytest puts tests/ on
``sys.path``: ``pythonpath`` in pyproject.toml), each named for what it owns:
``cli_helpers`` (the CLI in this process, a subprocess's end, the one-line
error check), ``crazyflie_safety`` (the realistic Crazyflie's calibration,
thrust law, default limits and dead-man envelope, and a safety machine armed
on the floor), ``ideal_vehicle`` (an ideal vehicle through the take-off),
``policies`` (ONNX policies a test makes: the shipped LQI that turns NaN above a height),
``repo_paths`` (the repository's files: ROOT, MODELS, REAL_FLIGHT), ``run_files``
(profile CSVs in, log.csv out: ``profile_csv``, ``read_log``, ``phases``,
``wait_for_phase``) and ``virtual_vehicles`` (the virtual Crazyflie and MAVLink
vehicle on free loopback ports, their own records, and cflib's link to the
Crazyflie with its unlock). They are functions, not fixtures, because the
tests call them with arguments, several times in one test, at collection time
(``MODELS`` in a parametrize) and from module-scoped fixtures, which cannot use
function-scoped ones; and they are not in this file because a conftest.py is not
a module to import from (pytest loads it by path, and it is not importable under
``--import-mode=importlib``).
"""

from __future__ import annotations

import pytest

IMPLY_SLOW = ("realtime", "train")


@pytest.hookimpl(tryfirst=True)  # before -m deselects: a realtime or train test is a slow test
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("slow") is None and any(item.get_closest_marker(name) for name in IMPLY_SLOW):
            item.add_marker(pytest.mark.slow)
