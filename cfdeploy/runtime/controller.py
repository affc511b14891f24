"""The contract every controller meets, whatever computes its action."""

from __future__ import annotations

from typing import Any, Protocol, Sequence

import numpy as np

from cfdeploy.runtime.card import ModelCard


class Controller(Protocol):
    card: ModelCard

    def reset(self) -> None:
        """Forget any internal state before a run."""

    def act(self, obs: Sequence[float]) -> float:
        """The command, in the physical unit of ``card.action``, already within its bounds.

        ``obs`` is the observation in the card's order (a list reused between
        ticks, or an array); the controller must not keep a reference to it.
        """

    def linear_gain(self) -> np.ndarray | None:
        """du/d(obs) where the controller is linear (for loop-transfer margins); None otherwise."""

    def describe(self) -> dict[str, Any]:
        """What ran, for the manifest."""
