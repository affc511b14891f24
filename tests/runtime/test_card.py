"""The model card checker: a card survives the round trip, and a bad one is named in one line."""

from __future__ import annotations

import copy
import json
import math
from typing import Any, Callable

import pytest

from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.runtime.card import card_from_dict, check_card
from cfdeploy.runtime.errors import BadInput
from sim.plants import make_plant, plant_spec


@pytest.fixture(scope="module")
def lqi_card():
    return design_lqi(make_plant("crazyflie")).card


def test_lqi_card_round_trips(lqi_card) -> None:
    assert card_from_dict(lqi_card.to_dict()) == lqi_card
    # Through JSON, as it travels in an ONNX file's metadata.
    again = card_from_dict(json.loads(lqi_card.to_json()))
    assert again == lqi_card
    assert again.sha256() == lqi_card.sha256()
    assert check_card(again, plant_spec("crazyflie")) == lqi_card


def _bad(card_dict: dict, mutate: Callable[[dict], Any]) -> str:
    data = copy.deepcopy(card_dict)
    mutate(data)
    with pytest.raises(BadInput) as info:
        card_from_dict(data)
    message = str(info.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize(
    ("path", "named"),
    [
        (("plant",), "'plant'"),
        (("algorithm",), "'algorithm'"),
        (("period_s",), "'period_s'"),
        (("observations",), "'observations'"),
        (("action",), "'action'"),
        (("cost",), "'cost'"),
        (("action", "low"), "action has no field 'low'"),
        (("action", "name"), "action has no field 'name'"),
        (("cost", "R"), "cost has no field 'R'"),
        (("cost", "Q"), "cost has no field 'Q'"),
        (("observations", 0, "kind"), "observations[0] has no field 'kind'"),
        (("observations", 1, "name"), "observations[1] has no field 'name'"),
    ],
)
def test_missing_field_is_named(lqi_card, path: tuple, named: str) -> None:
    def drop(data: dict) -> None:
        target = data
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    assert named in _bad(lqi_card.to_dict(), drop)


@pytest.mark.parametrize(
    ("mutate", "named"),
    [
        (lambda d: d.update(plant=3), "plant"),
        (lambda d: d.update(period_s="0.01"), "period_s"),
        (lambda d: d.update(period_s=True), "period_s"),
        (lambda d: d.update(observations={"z": "signal"}), "observations"),
        (lambda d: d.update(action=[-0.2, 0.2]), "action"),
        (lambda d: d["action"].update(low="-0.2"), "action.low"),
        (lambda d: d.update(cost="lqr"), "cost"),
        (lambda d: d["cost"].update(Q="diag(5, 0.5, 10)"), "cost.Q"),
        (lambda d: d["cost"].update(Q=[5.0, "0.5", 10.0]), "cost.Q[1]"),
        (lambda d: d["cost"].update(R=[20.0]), "cost.R"),
        (lambda d: d["observations"].__setitem__(0, "z"), "observations[0]"),
        (lambda d: d["observations"][0].update(name=7), "observations[0].name"),
        (lambda d: d.update(training=["ppo"]), "training"),
        (lambda d: d.update(export="yes"), "export"),
    ],
    ids=["plant", "period str", "period bool", "observations", "action", "action.low", "cost", "Q str", "Q item",
         "R", "observation", "observation name", "training", "export"],
)
def test_wrong_type_is_named(lqi_card, mutate, named: str) -> None:
    assert named in _bad(lqi_card.to_dict(), mutate)


@pytest.mark.parametrize(
    ("mutate", "named"),
    [
        (lambda d: d.update(period_s=math.nan), "period_s"),
        (lambda d: d.update(period_s=math.inf), "period_s"),
        (lambda d: d["action"].update(low=-math.inf), "action.low"),
        (lambda d: d["action"].update(high=math.nan), "action.high"),
        (lambda d: d["cost"]["Q"].__setitem__(2, math.nan), "cost.Q[2]"),
        (lambda d: d["cost"].update(R=math.inf), "cost.R"),
        (lambda d: d["observations"][2].update(clip=math.nan), "observations[2].clip"),
    ],
)
def test_non_finite_number_is_named(lqi_card, mutate, named: str) -> None:
    message = _bad(lqi_card.to_dict(), mutate)
    assert named in message and "finite" in message


def test_non_finite_number_from_json_text_is_refused(lqi_card) -> None:
    # Python's json reads NaN and Infinity; a card must still refuse them.
    text = lqi_card.to_json().replace('"period_s":0.01', '"period_s":NaN')
    with pytest.raises(BadInput, match="period_s"):
        card_from_dict(json.loads(text))


def test_bad_observation_kind_is_named(lqi_card) -> None:
    message = _bad(lqi_card.to_dict(), lambda d: d["observations"][1].update(kind="derivative"))
    assert "observations[1].kind" in message and "'derivative'" in message and "integral_error" in message


def test_signal_observation_without_a_signal_is_named(lqi_card) -> None:
    assert "observations[0]" in _bad(lqi_card.to_dict(), lambda d: d["observations"][0].update(signal=None))


@pytest.mark.parametrize(("low", "high"), [(0.2, 0.2), (0.3, -0.2)])
def test_action_bounds_must_be_ordered(lqi_card, low: float, high: float) -> None:
    def bounds(d: dict) -> None:
        d["action"].update(low=low, high=high)

    message = _bad(lqi_card.to_dict(), bounds)
    assert "action bounds" in message and "low < high" in message


def test_non_positive_period_and_clip_are_refused(lqi_card) -> None:
    assert "period_s" in _bad(lqi_card.to_dict(), lambda d: d.update(period_s=0.0))
    assert "observations[2].clip" in _bad(lqi_card.to_dict(), lambda d: d["observations"][2].update(clip=-1.0))


def test_unsupported_format_and_non_object_are_refused(lqi_card) -> None:
    assert "format" in _bad(lqi_card.to_dict(), lambda d: d.update(format=99))
    with pytest.raises(BadInput, match="not a JSON object"):
        card_from_dict([lqi_card.to_dict()])


def test_card_for_another_plant_is_refused(lqi_card) -> None:
    with pytest.raises(BadInput) as info:
        check_card(lqi_card, plant_spec("nmp"))
    message = str(info.value)
    assert "'crazyflie'" in message and "'nmp'" in message


def test_signal_the_plant_does_not_measure_is_named(lqi_card) -> None:
    data = lqi_card.to_dict()
    data["observations"][1].update(signal="pitch", name="pitch")
    card = card_from_dict(data)
    with pytest.raises(BadInput) as info:
        check_card(card, plant_spec("crazyflie"))
    message = str(info.value)
    assert "observations[1]" in message and "'pitch'" in message
    assert "vz" in message and "z" in message  # and says what it does measure


def test_action_unit_must_match_the_plant(lqi_card) -> None:
    data = lqi_card.to_dict()
    data["action"]["unit"] = "PWM"
    with pytest.raises(BadInput, match="action unit 'PWM'"):
        check_card(card_from_dict(data), plant_spec("crazyflie"))
