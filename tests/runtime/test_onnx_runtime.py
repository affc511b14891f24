"""ONNX controllers as a user meets them: shipped models pass acceptance, bad models are refused in one line.

Every broken model is built in tmp_path from a shipped LQI export (its card and
graph modified one thing at a time) and handed to the CLI, which must exit 2
with one line naming the problem, before the first tick.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pandas as pd
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from onnx import TensorProto, helper, numpy_helper
from repo_paths import MODELS

from cfdeploy.controllers.load import read_card
from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.controllers.onnx_io import CARD_KEY, OPSET, attach_card, card_of, linear_policy_graph, load_model
from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.criteria.acceptance import acceptance
from sim.plants import PLANTS, make_plant
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R

# At collection time: models shipped later are covered too. A TD-MPC2 planner graph is its controller's companion.
SHIPPED = sorted(p for p in MODELS.glob("*/*.onnx") if not p.name.endswith(".planner.onnx"))
EPS32 = float(np.finfo(np.float32).eps)


def nmp_lqi() -> onnx.ModelProto:
    return load_model(MODELS / "nmp" / "lqi.onnx")


def set_card_json(model: onnx.ModelProto, text: str) -> onnx.ModelProto:
    for prop in model.metadata_props:
        if prop.key == CARD_KEY:
            prop.value = text
    return model


def save(model: onnx.ModelProto, path: Path) -> Path:
    onnx.save(model, str(path))
    return path


# -- the shipped models -----------------------------------------------------------------------------


def test_every_plant_ships_an_lqi():
    assert {p.parent.name for p in SHIPPED if p.stem == "lqi"} == set(PLANTS)


# A model with a planner graph beside it plans (MPPI) every tick: its acceptance takes seconds, not tenths.
@pytest.mark.parametrize("path", [
    pytest.param(p, id=f"{p.parent.name}/{p.name}", marks=pytest.mark.slow if p.with_suffix(".planner.onnx").is_file() else ())
    for p in SHIPPED
])
def test_shipped_model_loads_and_passes_its_plants_acceptance(path):
    plant = path.parent.name
    controller = OnnxController(path, PLANTS[plant].spec)  # card checked against the plant, graph loaded
    assert controller.card.plant == plant  # the directory it ships in agrees with its card
    assert math.isfinite(controller.act([0.0] * len(controller.card.observations)))
    checks = acceptance(path, plant)
    failed = [f"{c.name}: {c.reason}" for c in checks if not c.passed]
    assert len(checks) == (4 if plant == "crazyflie" else 1)
    if path.stem == "lqi_study":  # the Crazyflie's LQI on the study's weights, shipped to compare, unfit to fly
        assert controller.card.cost["weights"] == "study"
        assert failed and any(c.passed for c in checks if c.name == "multistep"), failed  # it tracks the study's test
        return
    assert not failed, failed


def test_session_is_set_for_latency():
    controller = OnnxController(MODELS / "nmp" / "lqi.onnx", PLANTS["nmp"].spec)
    options = controller.session.get_session_options()
    assert options.intra_op_num_threads == 1
    assert options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"


# -- the exported LQI is the Python LQI -------------------------------------------------------------


@pytest.mark.parametrize("plant", list(PLANTS))
@pytest.mark.slow
def test_exported_lqi_runs_as_the_python_lqi(plant, tmp_path):
    py, ox = tmp_path / "python", tmp_path / "onnx"
    # The Crazyflie's lqi.onnx is its flight LQI, on the flight weights (the study's saturate on every step, where
    # float32 rounding of the command is carried on by a loop at the edge of its stability).
    weights = ("--Q", ",".join(str(q) for q in FLIGHT_Q), "--R", str(FLIGHT_R)) if plant == "crazyflie" else ()
    proc = cfdeploy("sim", "--plant", plant, "--controller", "lqi", *weights, "--out", py)
    assert proc.returncode == 0, proc.stderr
    exported = MODELS / plant / "lqi.onnx"
    proc = cfdeploy("sim", "--policy", exported, "--out", ox)
    assert proc.returncode == 0, proc.stderr

    # Tick by tick: the ONNX graph runs in float32, so the command may differ by a few roundings of
    # the gain's terms K_i obs_i (and the AUV, nonlinear, feeds that back); nothing more.
    log_py, log_ox = pd.read_csv(py / "log.csv"), pd.read_csv(ox / "log.csv")
    assert list(log_py.columns) == list(log_ox.columns) and len(log_py) == len(log_ox)
    u = next(c for c in log_py.columns if c.startswith("u ["))
    y = next(c for c in log_py.columns if c.startswith("y ["))
    K = np.asarray(read_card(exported).training["K"])
    obs = log_py[[c for c in log_py.columns if c.startswith("obs.")]].to_numpy()
    u_tol = 4 * EPS32 * float(np.max(np.abs(obs) @ np.abs(K)))
    assert np.max(np.abs(log_py[u] - log_ox[u])) <= u_tol
    assert np.allclose(log_py[y], log_ox[y], rtol=1e-5, atol=1e-6 * abs(PLANTS[plant].spec.step_reference))

    m_py = json.loads((py / "metrics.json").read_text())
    m_ox = json.loads((ox / "metrics.json").read_text())
    assert m_py["status"] == m_ox["status"] == "complete"
    step = abs(PLANTS[plant].spec.step_reference)
    # Absolute floors only where a metric sits at float32's noise: e_ss and overshoots near zero,
    # and IACER, which sums |du| and so adds up every tick's rounding of the command.
    floors = {"e_ss": 1e-5 * step, "M_p": 1e-3, "M_u": 1e-3, "IACER": len(log_py) * u_tol}
    for key, want in m_py["overall"].items():
        got = m_ox["overall"][key]
        if want is None:
            assert got is None, key
        else:
            assert got == pytest.approx(want, rel=1e-5, abs=floors.get(key, 1e-12)), key
    assert m_ox["overall"]["GM_dB"] is not None and m_ox["overall"]["DM_s"] is not None


# -- cards the runtime refuses, each before the first tick, in one line -----------------------------


def test_model_without_a_card_is_refused(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Identity", ["obs"], ["action"])], "bare",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 1])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    onnx.checker.check_model(model)
    path = save(model, tmp_path / "bare.onnx")
    line = assert_one_line_error(cfdeploy("sim", "--plant", "nmp", "--policy", path), "bare.onnx", "no model card")
    assert CARD_KEY in line
    assert not (tmp_path / "run").exists()


def test_card_that_is_not_json_is_refused(tmp_path):
    path = save(set_card_json(nmp_lqi(), '{"plant": "nmp", '), tmp_path / "broken.onnx")
    assert_one_line_error(cfdeploy("sim", "--policy", path), "broken.onnx", "not valid JSON")


def test_card_missing_a_field_is_refused(tmp_path):
    data = card_of(nmp_lqi()).to_dict()
    del data["action"]
    path = save(set_card_json(nmp_lqi(), json.dumps(data)), tmp_path / "noaction.onnx")
    assert_one_line_error(cfdeploy("sim", "--policy", path), "model card", "'action'")


def test_card_field_of_the_wrong_type_is_refused(tmp_path):
    data = card_of(nmp_lqi()).to_dict()
    data["period_s"] = "fast"
    path = save(set_card_json(nmp_lqi(), json.dumps(data)), tmp_path / "period.onnx")
    assert_one_line_error(cfdeploy("sim", "--policy", path), "period_s")


def test_card_for_another_plant_is_refused(tmp_path):
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", MODELS / "crazyflie" / "lqi.onnx", "--out", tmp_path / "run")
    assert_one_line_error(proc, "crazyflie", "nmp", "plant")
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_wrong_observation_size_is_refused(tmp_path):
    card = card_of(nmp_lqi())
    assert len(card.observations) == 3
    model = linear_policy_graph(np.ones(4), card.action.low, card.action.high, card)  # graph takes 4
    path = save(model, tmp_path / "four.onnx")
    line = assert_one_line_error(cfdeploy("sim", "--policy", path), "four.onnx", "3 observations")
    assert "[1, 4]" in line


def test_wrong_action_size_is_refused(tmp_path):
    model = nmp_lqi()
    gain = model.graph.initializer[[i.name for i in model.graph.initializer].index("gain")]
    gain.CopyFrom(numpy_helper.from_array(np.ones((3, 2), dtype=np.float32), "gain"))
    model.graph.output[0].type.tensor_type.shape.dim[1].dim_value = 2
    onnx.checker.check_model(model)
    path = save(model, tmp_path / "two.onnx")
    line = assert_one_line_error(cfdeploy("sim", "--policy", path), "two.onnx", "one action")
    assert "[1, 2]" in line


def test_an_integer_action_is_refused(tmp_path):
    model = nmp_lqi()
    final = model.graph.output[0].name
    model.graph.node[-1].output[0] = "real_action"
    model.graph.node.append(helper.make_node("Cast", ["real_action"], [final], to=TensorProto.INT64))
    model.graph.output[0].type.tensor_type.elem_type = TensorProto.INT64
    onnx.checker.check_model(model)
    path = save(model, tmp_path / "int.onnx")
    assert_one_line_error(cfdeploy("sim", "--policy", path), "int.onnx", "tensor(int64)", "tensor(double)")


def test_non_finite_weight_is_refused(tmp_path):
    model = nmp_lqi()
    gain = model.graph.initializer[[i.name for i in model.graph.initializer].index("gain")]
    values = numpy_helper.to_array(gain).copy()
    values[1, 0] = np.nan
    gain.CopyFrom(numpy_helper.from_array(values, "gain"))
    path = save(model, tmp_path / "nan.onnx")
    assert_one_line_error(cfdeploy("sim", "--policy", path), "nan.onnx", "'gain'", "NaN")


def test_file_that_is_not_onnx_is_refused(tmp_path):
    path = tmp_path / "noise.onnx"
    path.write_bytes(np.random.default_rng(0).bytes(300))
    assert_one_line_error(cfdeploy("sim", "--policy", path), "noise.onnx", "not a readable ONNX model")


def test_missing_file_is_refused(tmp_path):
    assert_one_line_error(cfdeploy("sim", "--policy", tmp_path / "gone.onnx"), "no model file", "gone.onnx")


def test_bare_name_that_is_not_shipped_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_one_line_error(cfdeploy("sim", "--policy", "nosuch.onnx"), "no shipped model", "nosuch.onnx", "crazyflie")
    assert_one_line_error(cfdeploy("sim", "--plant", "auv", "--policy", "nosuch"), "nosuch.onnx", "auv")


def test_rate_that_disagrees_with_the_card_is_refused(tmp_path):
    proc = cfdeploy("sim", "--policy", MODELS / "nmp" / "lqi.onnx", "--rate", 20, "--out", tmp_path / "run")
    assert_one_line_error(proc, "--rate", "20", "0.1 s")
    assert not (tmp_path / "run").exists()
    proc = cfdeploy("sim", "--policy", MODELS / "nmp" / "lqi.onnx", "--rate", 10, "--no-margins", "--out", tmp_path / "ok")
    assert proc.returncode == 0, proc.stderr  # the card's own rate is accepted


# -- a controller that returns NaN at run time -------------------------------------------------------


def nan_after_integral(card, gain: np.ndarray, threshold: float) -> onnx.ModelProto:
    """The LQI plus 0 * sqrt(threshold - integral_e): exact LQI until the integral passes threshold, then NaN."""
    n = len(card.observations)
    select = np.zeros((n, 1), dtype=np.float32)
    select[-1, 0] = -1.0
    nodes = [
        helper.make_node("MatMul", ["obs", "gain"], ["raw"]),
        helper.make_node("Clip", ["raw", "low", "high"], ["lqi"]),
        helper.make_node("MatMul", ["obs", "select"], ["minus_integral"]),
        helper.make_node("Add", ["minus_integral", "threshold"], ["room"]),
        helper.make_node("Sqrt", ["room"], ["root"]),  # NaN once the integral passes the threshold
        helper.make_node("Mul", ["root", "zero"], ["nothing_or_nan"]),
        helper.make_node("Add", ["lqi", "nothing_or_nan"], ["action"]),
    ]
    f32 = lambda v: np.array(v, dtype=np.float32)  # noqa: E731
    graph = helper.make_graph(
        nodes, "nan_at_run_time",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, n])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])],
        initializer=[
            numpy_helper.from_array(np.asarray(gain, dtype=np.float32).reshape(n, 1), "gain"),
            numpy_helper.from_array(f32(card.action.low), "low"),
            numpy_helper.from_array(f32(card.action.high), "high"),
            numpy_helper.from_array(select, "select"),
            numpy_helper.from_array(f32(threshold), "threshold"),
            numpy_helper.from_array(f32(0.0), "zero"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    onnx.checker.check_model(model)
    return attach_card(model, card)


def test_nan_action_at_run_time_ends_the_run_with_a_fault(tmp_path):
    lqi = design_lqi(make_plant("nmp"))
    card = replace(lqi.card, algorithm="nan-test", training={})  # no LQI gain in the card: not linear
    path = save(nan_after_integral(card, lqi.linear_gain(), threshold=1.0), tmp_path / "nan_later.onnx")
    # Every weight is finite: the runtime must accept the model and meet the NaN only at run time.
    OnnxController(path, PLANTS["nmp"].spec)
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--policy", path, "--out", out)
    # A fault (the controller broke) is not a result to trust: exit 1, not 2 (no usage error),
    # with the event printed on stderr and every tick up to it recorded.
    assert proc.returncode == 1, proc.stderr
    assert "non_finite_action" in proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())  # valid JSON: NaN was written as null
    assert metrics["status"] == "fault" and metrics["stable"] is False
    [event] = metrics["events"]
    assert event["kind"] == "non_finite_action" and "nan" in event["reason"]
    assert json.loads((out / "manifest.json").read_text())["status"] == "fault"
    log = pd.read_csv(out / "log.csv")
    assert 3 <= len(log) < 250  # some good ticks, then it stopped
    assert np.isnan(log["u [-]"].iloc[-1]) and np.isfinite(log["u [-]"].iloc[:-1]).all()
    assert log["t [s]"].iloc[-1] == pytest.approx(event["t_s"])
    assert log["obs.integral_e [- s]"].iloc[-1] > 1.0 >= log["obs.integral_e [- s]"].iloc[-2]
    assert (out / "plot.png").is_file()


# -- inspect -----------------------------------------------------------------------------------------


def test_inspect_prints_the_card():
    proc = cfdeploy("inspect", MODELS / "crazyflie" / "lqi.onnx")
    assert proc.returncode == 0, proc.stderr
    card = json.loads(proc.stdout)
    assert card["plant"] == "crazyflie" and card["algorithm"] == "lqi"
    assert [o["name"] for o in card["observations"]] == ["z", "vz", "integral_e"]
    assert card["action"]["unit"] == "N" and card["period_s"] == 0.01
    assert card == read_card(MODELS / "crazyflie" / "lqi.onnx").to_dict()


def test_inspect_of_a_bad_file_is_one_line(tmp_path):
    path = tmp_path / "junk.onnx"
    path.write_bytes(b"not a model\n" * 20)
    assert_one_line_error(cfdeploy("inspect", path), "junk.onnx")
    path = save(set_card_json(nmp_lqi(), "[1, 2"), tmp_path / "badcard.onnx")
    assert_one_line_error(cfdeploy("inspect", path), "badcard.onnx", "JSON")
    assert_one_line_error(cfdeploy("inspect", tmp_path / "absent.onnx"), "absent.onnx")


# -- finding the model and its plant -----------------------------------------------------------------


def test_bare_name_resolves_in_trained_models_of_the_plant(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # found beside the package, whatever the working directory
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", "lqi.onnx", "--no-margins", "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["plant"]["name"] == "nmp"
    assert manifest["controller"]["model"] == "lqi.onnx"
    assert manifest["controller"]["card_sha256"] == read_card(MODELS / "nmp" / "lqi.onnx").sha256()


def test_plant_of_a_model_given_by_path_comes_from_its_card(tmp_path):
    path = tmp_path / "heading_controller.onnx"  # neither its name nor its folder says auv
    shutil.copy(MODELS / "auv" / "lqi.onnx", path)
    proc = cfdeploy("sim", "--policy", path, "--no-margins", "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert manifest["plant"]["name"] == "auv"
    assert metrics["status"] == "complete" and metrics["segments"][0]["r_to"] == 10.0
    assert manifest["loop"]["rate_hz"] == pytest.approx(10.0)
