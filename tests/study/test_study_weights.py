"""The study's weights, identified from its LQI rows: our LQI on the plants' weights beside the study's row."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cfdeploy.controllers.load import read_card, trained_models_dir
from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.study.study_weights import NOT_FITTED, check_weights, study_lqi_row, table_lines
from sim.plants import make_plant

# The closest fit of each plant that does not reproduce the study's row (docs/study.md, "The study's weights"):
# our M_p (%), t_s (s), ISE and IACE on the nominal test with the plant's weights.
CLOSEST = {
    "tms": {"M_p": 7.39, "t_s": 8.27, "ISE": 2.35, "IACE": 1.255},
    "auv": {"M_p": 7.62, "t_s": 7.56, "ISE": 154.0, "IACE": 3.66},
    "crazyflie": {"M_p": 40.9, "t_s": 4.18, "ISE": 0.344, "IACE": 2.30},
}


def test_the_nmp_lqi_on_the_study_s_weights_gives_the_study_s_row():
    fit = check_weights("nmp")
    assert fit.weights.Q == (0.0, 0.0, 1.0) and fit.weights.R == 1.0
    assert fit.reproduced
    assert abs(fit.ours["M_p"] - fit.study["M_p"]) <= 3.0
    for key in ("t_s", "ISE", "IACE"):
        assert fit.ours[key] == pytest.approx(fit.study[key], rel=0.15), key


@pytest.mark.parametrize("plant", sorted(CLOSEST))
def test_the_other_plants_give_the_documented_closest_fit(plant):
    fit = check_weights(plant)
    for key, value in CLOSEST[plant].items():
        assert fit.ours[key] == pytest.approx(value, rel=0.02), key
    # Where ours is off, the study's own figures say why: each figure no weights can give is named with its reason.
    text = "\n".join(table_lines(fit))
    for key in NOT_FITTED[plant]:
        assert f"not fitted, {key}:" in text
    assert "does not reproduce" in text


def test_every_plant_has_the_study_s_full_lqi_row():
    for plant in ("nmp", "tms", "auv"):
        assert set(study_lqi_row(plant)) == {"t_r", "M_p", "t_s", "ISE", "ITAE", "IACE", "IACER", "u_max", "GM_dB", "DM_s"}
    assert "GM_dB" not in study_lqi_row("crazyflie")  # its table gives no margins


def test_an_lqi_card_names_its_weights():
    assert design_lqi(make_plant("tms")).card.cost["weights"] == "study"
    assert design_lqi(make_plant("tms"), Q=[1.0] * 5, R=1.0).card.cost["weights"] == "custom"
    flight = read_card(trained_models_dir() / "crazyflie" / "lqi.onnx")
    assert flight.cost == {"Q": [5.0, 0.5, 10.0], "R": 20.0, "weights": "flight"}


def test_an_unknown_plant_is_one_line_and_exit_2():
    proc = subprocess.run([sys.executable, "-m", "cfdeploy.study.study_weights", "--plant", "boat"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unknown plant 'boat'" in proc.stderr
    assert proc.stdout == ""
