"""Replay a run through a policy: is every command in the log the one the policy computes?

``replay_run`` reads a run directory (a simulation, a flight, an imported
log), feeds each tick's observation to the policy and compares, tick by
tick, the command that was sent with the policy's. Where something other
than the policy decided, the tick is marked with what decided:

- a flight's phases other than FLYING (lift-off, take-off, landing, a
  failsafe landing; and the ground phases, where the policy does not run),
  from log.csv's ``phase`` column;
- the recovery controller of run-time assurance (``--recovery``), from
  log.csv's ``ctl`` column (``recovery (run-time assurance)``);
- the safety machine's clamp or rate limit: the thrust sent (``thrust``, N)
  is not ``hover + thrust_scale * (hover / calibration's hover) * u``, the
  hover the take-off found (the manifest's ``takeoff``), or the
  calibration's for a flight from before the take-off measured it
  (``safety clip``).

The figure is the largest difference over the ticks the policy decided.
A float32 graph rounds its command to about ``ROUNDING_SHARE`` of the action
range (and log.csv keeps 10 significant digits), so a difference within
``rounding_bound`` is none.

The observations are log.csv's ``obs.*`` columns where the run logged the
ones the policy reads. A foreign log (``cfdeploy report --import``) has none:
they are rebuilt from its r and y with the card's observation rule (the
runtime's ``ObservationBuilder``, at the log's own time steps), plant
states from the log's columns of the same name. A run whose card differs
from the policy's says what differs, and reads what it can from the log.

The pure part (``policy_commands``, ``deciders``, ``card_differences``) works
over arrays and dicts; ``replay_run`` is the reading around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.record.foreign_columns import ROLE_WORDS, header_words
from cfdeploy.record.reader import read_run
from cfdeploy.runtime.card import ModelCard, ObservationSpec
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.observation import ObservationBuilder

ROUNDING_SHARE = 1e-6  # of the action range: what a float32 graph's command is rounded to (about 2**-20)
POLICY = "policy"
SAFETY_CLIP = "safety clip"
FOREIGN = "unknown (a log from elsewhere)"
NOT_RUN = "not run"  # the policy did not run on the tick (no reference: on the ground)
RECOVERY = "recovery (run-time assurance)"  # the recovery controller flew the tick (log.csv's ctl)


@dataclass
class Replay:
    """A run replayed through a policy, per tick; ``largest`` is the figure (over the policy's ticks)."""

    run: Path
    policy: Path
    kind: str  # sim, flight or import
    tick: np.ndarray
    t: np.ndarray
    u_sent: np.ndarray  # the command sent, in the policy's units
    u_logged: np.ndarray  # the log's u: the policy's action as the run computed it
    u_policy: np.ndarray  # the policy's action, recomputed here
    decided_by: list[str]
    bound: float
    notes: list[str] = field(default_factory=list)
    card_differences: list[str] = field(default_factory=list)

    @property
    def difference(self) -> np.ndarray:
        """u_sent - u_policy per tick (NaN where either is missing)."""
        return self.u_sent - self.u_policy

    def _policy_mask(self) -> np.ndarray:
        decided = np.array(self.decided_by, dtype=object)
        return ((decided == POLICY) | (decided == FOREIGN)) & np.isfinite(self.difference)

    @property
    def largest(self) -> tuple[float, int | None]:
        """The largest |u_sent - u_policy| over the ticks the policy decided, and its tick (None: no such tick)."""
        mask = self._policy_mask()
        if not mask.any():
            return 0.0, None
        i = int(np.argmax(np.where(mask, np.abs(self.difference), -1.0)))
        return float(abs(self.difference[i])), int(self.tick[i])

    @property
    def unexplained(self) -> np.ndarray:
        """The policy's ticks whose difference is beyond the rounding bound."""
        return self._policy_mask() & (np.abs(np.nan_to_num(self.difference)) > self.bound)

    def counts(self) -> dict[str, int]:
        counted: dict[str, int] = {}
        for who in self.decided_by:
            counted[who] = counted.get(who, 0) + 1
        return counted

    def rows(self) -> list[tuple]:
        """Per tick: tick, t, decided by, u sent, u logged, u policy, difference."""
        return [(int(k), float(t), who, float(s), float(lg), float(p), float(d))
                for k, t, who, s, lg, p, d in zip(self.tick, self.t, self.decided_by, self.u_sent, self.u_logged,
                                                  self.u_policy, self.difference)]


def rounding_bound(card: ModelCard) -> float:
    """What float32 rounding can make of a command: ``ROUNDING_SHARE`` of the card's action range."""
    return ROUNDING_SHARE * (card.action.high - card.action.low)


def policy_commands(act: Callable[[np.ndarray], float], obs: np.ndarray) -> np.ndarray:
    """The policy's action on each row of ``obs`` (n_ticks, n_obs); NaN where a row is not finite (no observation)."""
    out = np.full(len(obs), np.nan)
    for i, row in enumerate(obs):
        if np.all(np.isfinite(row)):
            out[i] = act(row)
    return out


def deciders(phase: list[str] | None, u_logged: np.ndarray, u_sent: np.ndarray, bound: float) -> list[str]:
    """What decided each tick's command: the policy, a flight phase, the safety clip, or (no phases) unknown."""
    if phase is None:
        return [POLICY] * len(u_logged)
    decided = []
    for name, u, sent in zip(phase, u_logged, u_sent):
        if name != "flying":
            decided.append(name if np.isfinite(u) else f"{name} ({NOT_RUN})")
        elif not np.isfinite(u):
            decided.append(f"flying ({NOT_RUN})")
        elif not abs(sent - u) <= bound:
            decided.append(SAFETY_CLIP)
        else:
            decided.append(POLICY)
    return decided


def _describe_obs(o: dict[str, Any]) -> str:
    what = o.get("signal") if o.get("kind") == "signal" else o.get("kind")
    return f"{what}{'' if o.get('clip') is None else ' (clip ' + format(o['clip'], 'g') + ')'}"


def card_differences(logged: dict[str, Any] | None, given: ModelCard) -> list[str]:
    """What differs between the run's card (its manifest's) and the policy's, one line each; [] when the same."""
    if logged is None:
        return []
    theirs = given.to_dict()
    lines = []
    for key in ("plant", "algorithm", "period_s", "action", "cost"):
        if logged.get(key) != theirs.get(key):
            lines.append(f"{key}: the run's {logged.get(key)!r}, the policy's {theirs.get(key)!r}")
    mine_obs = [_describe_obs(o) for o in logged.get("observations", [])]
    their_obs = [_describe_obs(o) for o in theirs["observations"]]
    if mine_obs != their_obs:
        lines.append(f"observations: the run's [{', '.join(mine_obs)}], the policy's [{', '.join(their_obs)}]")
    for key in ("training", "export"):
        if logged.get(key) != theirs.get(key):
            lines.append(f"{key}: differs (another model, or the same one exported again)")
    return lines


def _same_entry(a: ObservationSpec, b: dict[str, Any]) -> bool:
    return a.kind == b.get("kind") and a.signal == b.get("signal") and a.clip == b.get("clip")


def _signal_column(columns: dict[str, np.ndarray], signal: str, logged_obs: list[dict[str, Any]]) -> tuple[str, np.ndarray] | None:
    """A column of the log holding plant signal ``signal``: an obs column of the run's card, src.<signal>, or its role's names."""
    for o in logged_obs:
        if o.get("kind") == "signal" and o.get("signal") == signal and f"obs.{o['name']}" in columns:
            return f"obs.{o['name']}", columns[f"obs.{o['name']}"]
    words = ROLE_WORDS.get(signal, (signal,))
    for word in words:
        for name, values in columns.items():
            if name.startswith("src.") and header_words(name[4:]) == word:
                return name, values
    return None


def replay_observations(card: ModelCard, columns: dict[str, np.ndarray], logged: dict[str, Any] | None,
                        output_name: str) -> tuple[np.ndarray, list[str]]:
    """The policy's observation per tick (n_ticks, n_obs) from the log, and how each entry was found."""
    logged_obs = (logged or {}).get("observations", [])
    t, r, y = columns["t"], columns["r"], columns["y"]
    n = len(t)
    obs = np.full((n, len(card.observations)), np.nan)
    rebuild: list[int] = []
    notes = []
    for i, entry in enumerate(card.observations):
        match = next((o for o in logged_obs if _same_entry(entry, o) and f"obs.{o['name']}" in columns), None)
        if match is not None:
            obs[:, i] = columns[f"obs.{match['name']}"]
            continue
        if entry.kind != "signal" or entry.signal in ("y", output_name):
            rebuild.append(i)
            continue
        found = _signal_column(columns, entry.signal, logged_obs)
        if found is None:
            raise BadInput(f"the policy observes {entry.signal!r}, which the run's log does not hold "
                           f"(columns: {', '.join(columns)})")
        obs[:, i] = found[1]
        notes.append(f"observation {entry.name!r} read from the log's column {found[0]!r}")
    if rebuild:
        builder = ObservationBuilder(card.observations, "y", card.period_s)
        for k in range(n):
            if not (np.isfinite(r[k]) and np.isfinite(y[k])):
                builder.reset()  # the policy is not in control: it starts again when it is
                continue
            signals = {e.signal: float(obs[k, i]) for i, e in enumerate(card.observations) if i not in rebuild and e.signal}
            row = builder.build({**signals, "y": float(y[k]), output_name: float(y[k])}, float(r[k]), float(t[k]))
            for i in rebuild:
                obs[k, i] = row[i]
        names = ", ".join(card.observations[i].name for i in rebuild)
        rule = ("; the integral += e dt at the log's own time steps, clipped as the card says"
                if any(card.observations[i].kind == "integral_error" for i in rebuild) else "")
        notes.append(f"observation{'s' if len(rebuild) > 1 else ''} {names} rebuilt from the log's r and y with the card's rule{rule}")
    return obs, notes


def _find(data: Any, key: str) -> Any:
    """The first value under ``key`` anywhere in nested dicts."""
    if isinstance(data, dict):
        if key in data:
            return data[key]
        for value in data.values():
            found = _find(value, key)
            if found is not None:
                return found
    return None


def replay_run(run_dir: Path, policy: str | Path) -> Replay:
    """Replay ``run_dir`` through the ONNX ``policy`` (a path, or a bare name in trained_models/<the run's plant>/).

    ``BadInput`` for what cannot be replayed.
    """
    from cfdeploy.controllers.load import resolve_policy
    from cfdeploy.controllers.onnx_policy import OnnxController
    from sim.plants import PLANTS

    run = read_run(run_dir)
    columns = run.log.columns
    for needed in ("t", "r", "y", "u"):
        if needed not in columns:
            raise BadInput(f"{run.log.path}: no {needed!r} column; replay needs t, r, y and u")
    plant = run.manifest.plant.get("name", "")
    if plant not in PLANTS:
        raise BadInput(f"{run.path}: the run's plant {plant!r} is not one of {', '.join(PLANTS)}")
    spec = PLANTS[plant].spec
    policy = resolve_policy(policy, plant)
    controller = OnnxController(policy, spec)
    card = controller.card
    logged = run.manifest.controller.get("card")
    notes = list(run.notes)
    differences = card_differences(logged, card)
    if run.manifest.kind == "import":
        notes.append("a log from elsewhere: its observations are rebuilt, and its differences say how far this policy is "
                     "from what flew, not whether the log is the policy's")
    obs, found = replay_observations(card, columns, logged, spec.output)
    notes.extend(found)
    u_policy = policy_commands(controller.act, obs)
    u_logged = np.asarray(columns["u"], dtype=float)
    bound = rounding_bound(card)
    phase_names = None
    u_sent = u_logged.copy()
    if "phase" in columns:
        codes = _find(run.manifest.sections, "phase_codes") or {}
        names = {int(v): k for k, v in codes.items()}
        phase_names = [names.get(int(c), f"phase {int(c)}") if np.isfinite(c) else "?" for c in columns["phase"]]
        if "thrust" in columns:
            hover = _find(run.manifest.sections, "hover_thrust_n")
            scale = _find(run.manifest.sections, "thrust_scale") or 1.0
            if hover is None:
                raise BadInput(f"{run.path}: a flight log without the hover thrust in its manifest; cannot tell the thrust sent")
            takeoff = run.manifest.sections.get("hover") or {}
            if "hover" in columns and takeoff.get("calibration_hover_n"):
                # Each tick's policy thrust was taken about the hover logged with it (following the vehicle in FLYING).
                hover = np.asarray(columns["hover"], dtype=float)
                scale = float(scale) * hover / float(takeoff["calibration_hover_n"])
                notes.append("the command sent: (thrust - the tick's hover) / (thrust_scale x hover / calibration's hover)")
            elif takeoff.get("found_hover_n") is not None:
                # The profile flew on the hover its take-off found, the policy's deviation scaled with it.
                found = float(takeoff["found_hover_n"])
                scale, hover = float(scale) * found / float(takeoff["calibration_hover_n"]), found
                notes.append(f"the command sent: (thrust - {hover:g} N, the hover the take-off found) / "
                             f"{scale:g} (thrust_scale x found / calibration's hover)")
            else:
                notes.append(f"the command sent: (thrust - {float(hover):g} N hover) / thrust_scale {float(scale):g}")
            u_sent = (np.asarray(columns["thrust"], dtype=float) - np.asarray(hover, dtype=float)) / np.asarray(scale, dtype=float)
    decided = deciders(phase_names, u_logged, u_sent, bound) if run.manifest.kind != "import" else [FOREIGN] * len(u_logged)
    if "ctl" in columns:  # run-time assurance: the recovery controller flew these ticks, not the policy
        decided = [RECOVERY if c == 1.0 else who for who, c in zip(decided, columns["ctl"])]
        if RECOVERY in decided:
            notes.append("run-time assurance: the ticks the recovery controller flew (log.csv's ctl) are marked, not the policy's")
    return Replay(run.path, policy, run.manifest.kind, np.asarray(columns.get("tick", np.arange(len(u_logged)))),
                  np.asarray(columns["t"]), u_sent, u_logged, u_policy, decided, bound, notes, differences)
