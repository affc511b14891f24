"""Bring your own policy (docs/bring_your_own_policy.md): a foreign ONNX actor carded with one command, run, and checked.

The actor observes [integral of e (clipped at 5), x1, x2] of the nmp plant
and outputs 25 * tanh(.): a gain that settles the plant only with the
states in this order, so a swapped declaration fails the acceptance test
with its metrics.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import ROOT

pytestmark = pytest.mark.train  # the actor is built and exported with torch

GAIN = (3.0, -8.0, 0.5)  # u = 3 * integral - 8 x1 + 0.5 x2 before the tanh; with x1 and x2 swapped it never settles
BOUND, CLIP = 25.0, 5.0


def _actor():
    import torch
    from torch import nn

    actor = nn.Sequential(nn.Linear(3, 1))
    with torch.no_grad():
        actor[0].weight[:] = torch.tensor([GAIN], dtype=torch.float32) / BOUND
        actor[0].bias.zero_()
    return actor.eval()


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    import torch

    path = tmp_path_factory.mktemp("foreign") / "actor.onnx"
    torch.onnx.export(_actor(), (torch.zeros(1, 3),), str(path), input_names=["state"], output_names=["raw"],
                      dynamo=True, external_data=False, opset_version=18)
    return path


DECLARE = ["--plant", "nmp", "--obs", f"integral_error:clip={CLIP:g}", "--obs", "x1", "--obs", "x2",
           "--action", f"tanh:{BOUND:g}", "--clip", "-3,3"]


def _python_loop(duration_s: float = 25.0) -> np.ndarray:
    """The same actor in a plain loop of the same plant: y at each tick (the integral rule: += e dt, clipped)."""
    import torch

    from sim.plants import make_plant

    actor = _actor()
    plant = make_plant("nmp")
    plant.reset()
    period, integral, ys = 0.1, 0.0, []
    for _ in range(int(round(duration_s / period))):
        signals = plant.signals()
        ys.append(signals["y"])
        integral = min(max(integral + (1.0 - signals["y"]) * period, -CLIP), CLIP)
        with torch.no_grad():
            raw = actor(torch.tensor([[integral, signals["x1"], signals["x2"]]], dtype=torch.float32)).item()
        plant.advance(min(max(BOUND * np.tanh(raw), -3.0), 3.0), period)
    return np.array(ys)


def test_carded_with_one_command_runs_and_matches_a_python_loop(foreign, tmp_path):
    before = foreign.read_bytes()
    carded = tmp_path / "carded.onnx"
    proc = cfdeploy("models", "card", foreign, *DECLARE, "--out", carded)
    assert proc.returncode == 0, proc.stderr
    assert "nominal step: pass" in proc.stdout
    assert foreign.read_bytes() == before  # the input file is never changed
    run = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", carded, "--out", run, "--no-margins")
    assert proc.returncode == 0, proc.stderr
    with open(run / "log.csv") as f:
        rows = list(csv.DictReader(f))
    y = np.array([float(row["y [-]"]) for row in rows])
    expected = _python_loop()
    n = min(len(y), len(expected))
    assert n >= 240
    assert np.max(np.abs(y[:n] - expected[:n])) < 1e-4
    card = json.loads(cfdeploy("inspect", carded).stdout)
    assert [o["kind"] for o in card["observations"]] == ["integral_error", "signal", "signal"]
    assert card["observations"][0]["clip"] == CLIP and card["action"]["low"] == -3.0


def test_a_declaration_file_cards_the_same_graph(foreign, tmp_path):
    decl = tmp_path / "card.toml"
    decl.write_text('plant = "nmp"\n[[observations]]\nkind = "integral_error"\nclip = 5\n'
                    '[[observations]]\nsignal = "x1"\n[[observations]]\nsignal = "x2"\n'
                    '[action]\nmap = "tanh"\nbound = 25\nclip = [-3, 3]\n')
    proc = cfdeploy("models", "card", foreign, "--declaration", decl, "--out", tmp_path / "c.onnx")
    assert proc.returncode == 0, proc.stderr


def test_states_swapped_fail_the_acceptance_with_their_metrics(foreign, tmp_path):
    swapped = [a.replace("x1", "X").replace("x2", "x1").replace("X", "x2") for a in DECLARE]
    proc = cfdeploy("models", "card", foreign, *swapped, "--out", tmp_path / "c.onnx")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    line = next(line for line in proc.stdout.splitlines() if "nominal step" in line)
    assert "FAIL" in line and "e_ss" in line and "t_s" in line


@pytest.mark.parametrize("change, words", [
    (["--obs", "e"], ["4 observation entries", "[1, 3]"]),  # an entry too many
    (None, ["no clip is declared"]),  # the action clip left out: 25 tanh reaches beyond the plant's +-3
    (["--obs", "x3"], ["x3", "does not measure"]),
    (["--obs", "integral_error:clip=5,accumulate=trapezoid"], ["accumulate", "euler"]),
])
def test_wrong_declarations_are_one_line(foreign, tmp_path, change, words):
    args = DECLARE[:-2] if change is None else DECLARE + change
    proc = cfdeploy("models", "card", foreign, *args, "--out", tmp_path / "c.onnx")
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "c.onnx").exists()


@pytest.mark.parametrize("text, words", [
    ('plant = "nmp"\n[[observations]\nkind = "error"\n', ["card.toml", "not valid TOML"]),
    ('plant = "nmp"\nobservations = ["e", "x1", "x2"]\ncolour = "red"\n', ["unknown field", "colour"]),
    ('plant = "nmp"\nobservations = ["x1", "x1", "x2"]\n[action]\nclip = [-3, 3]\n', ["named 'x1'"]),
    ('plant = "nmp"\nobservations = ["e", "x1", "x2"]\n[action]\nmap = "softsign"\n', ["action.map", "identity, tanh, linear"]),
])
def test_a_wrong_declaration_file_is_one_line(foreign, tmp_path, text, words):
    decl = tmp_path / "card.toml"
    decl.write_text(text)
    assert_one_line_error(cfdeploy("models", "card", foreign, "--declaration", decl, "--out", tmp_path / "c.onnx"), *words)


def test_the_input_file_is_not_the_output(foreign):
    assert_one_line_error(cfdeploy("models", "card", foreign, *DECLARE, "--out", foreign), "never changed")


@pytest.mark.parametrize("how", ["whole", "torchscript"])
def test_a_torch_actor_is_imported_through_the_parity_gate(tmp_path, how):
    import torch

    actor, path = _actor(), tmp_path / "actor.pt"
    if how == "whole":
        torch.save(actor, path)
    else:
        torch.jit.script(actor).save(str(path))
    decl = tmp_path / "card.json"
    decl.write_text(json.dumps({"plant": "nmp", "observations": [{"kind": "integral_error", "clip": CLIP}, "x1", "x2"],
                                "action": {"map": "tanh", "bound": BOUND, "clip": [-3, 3]}}))
    proc = cfdeploy("models", "import", path, "--card", decl, "--out", tmp_path / "c.onnx")
    assert proc.returncode == 0, proc.stderr
    assert "parity error" in proc.stderr and "nominal step: pass" in proc.stdout
    card = json.loads(cfdeploy("inspect", tmp_path / "c.onnx").stdout)
    assert card["export"]["parity_max_abs_error"] < 1e-5


def test_a_state_dict_is_refused_in_one_line(tmp_path):
    import torch

    path = tmp_path / "actor.pt"
    torch.save(_actor().state_dict(), path)
    decl = tmp_path / "card.json"
    decl.write_text(json.dumps({"plant": "nmp", "observations": ["integral_error", "x1", "x2"],
                                "action": {"map": "tanh", "bound": BOUND, "clip": [-3, 3]}}))
    assert_one_line_error(cfdeploy("models", "import", path, "--card", decl, "--out", tmp_path / "c.onnx"), "state dict")


def test_the_worked_example_in_the_docs_declares_what_the_card_command_reads():
    from cfdeploy.controllers.foreign_declaration import declaration_from_dict

    tomllib = pytest.importorskip("tomllib")  # Python 3.11 on

    text = (ROOT / "docs" / "bring_your_own_policy.md").read_text()
    script = text.split("```python\n")[2].split("```")[0]  # the first block is the five-line state-dict export
    compile(script, "bring_your_own_policy.md", "exec")
    decl = declaration_from_dict(tomllib.loads(text.split("```toml\n")[1].split("```")[0]))
    assert [e.kind for e in decl.observations] == ["error", "signal", "signal", "integral_error"]
