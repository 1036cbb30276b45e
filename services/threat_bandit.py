"""Learned threat selection: a bandit over the threats of the maneuver table, rewarded by the ego's
avoidable failures.

The paper leaves "learned threat selection" to future work; its risky agent and maneuver follow
fixed rules. Here the scheduler keeps one :class:`ThreatBandit` for the whole run (every actor's
encounters update it) and draws each challenging episode's threat from it::

    bandit = ThreatBandit()                        # uniform over the seven threats
    order = bandit.draw(rng)                       # [(key, p), ...]: the draw first, then the rest
    spec_threats = bandit.draw_threats(rng)        # the same as EpisodeSpec.threats carries it
    bandit.update("same_ahead.sudden_brake", failure=True)
    bandit.probabilities()                         # {key: p}, each p >= floor

Each threat's failure rate is a discounted Beta estimate, ``(failures + a) / (encounters + a + b)``,
where every update first multiplies all counts by ``discount``: the ego learns, so old encounters
count less (with 0.99, about the last 100 encounters of the run). The probabilities are a softmax of
those rates at ``temperature``, mixed with a floor: ``p_i = floor + (1 - K floor) softmax(rate /
temperature)_i``, so every threat keeps at least ``floor`` and the mix never collapses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from actors.adversary.risky import THREATS
from proto.threats import ThreatDraw, threat_key

THREAT_KEYS: tuple[str, ...] = tuple(threat_key(mode, maneuver) for mode, maneuver in THREATS)
"""The seven threats of the maneuver table, ``<relative mode>.<maneuver>``."""

MIN_FLOOR = 0.05
"""Every threat keeps at least this probability."""


class ThreatBandit:
    """A softmax bandit with a floor over failure-rate estimates (see the module docstring)."""

    def __init__(
        self,
        threats: Sequence[str] = THREAT_KEYS,
        *,
        floor: float = MIN_FLOOR,
        temperature: float = 0.1,
        discount: float = 0.99,
        prior: tuple[float, float] = (1.0, 1.0),
    ) -> None:
        self.threats = tuple(threats)
        k = len(self.threats)
        if k < 2 or len(set(self.threats)) != k:
            raise ValueError(f"a threat bandit needs at least two distinct threats, got {list(self.threats)}")
        if not MIN_FLOOR <= floor <= 1.0 / k:
            raise ValueError(f"threat floor {floor!r} is invalid; allowed: {MIN_FLOOR} <= floor <= 1/{k}")
        if not temperature > 0:
            raise ValueError(f"threat temperature {temperature!r} is invalid; allowed: > 0")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"threat discount {discount!r} is invalid; allowed: 0 < discount <= 1")
        if not (prior[0] > 0 and prior[1] > 0):
            raise ValueError(f"threat prior {prior!r} is invalid; allowed: two numbers > 0")
        self.floor, self.temperature, self.discount = float(floor), float(temperature), float(discount)
        self.prior = (float(prior[0]), float(prior[1]))
        self.encounters = np.zeros(k)
        """Discounted encounters per threat."""
        self.failures = np.zeros(k)
        """Discounted avoidable failures per threat."""
        self.updates = 0
        """Outcomes seen, all threats together."""

    def rates(self) -> np.ndarray:
        """The estimated failure rate of each threat, in ``threats`` order."""
        a, b = self.prior
        return (self.failures + a) / (self.encounters + a + b)

    def _p(self) -> np.ndarray:
        z = self.rates() / self.temperature
        soft = np.exp(z - z.max())
        soft /= soft.sum()
        return self.floor + (1.0 - len(self.threats) * self.floor) * soft

    def probabilities(self) -> dict[str, float]:
        return dict(zip(self.threats, self._p().tolist(), strict=True))

    def draw(self, rng: np.random.Generator) -> list[tuple[str, float]]:
        """Every threat once, in a random order drawn by the probabilities without replacement: the
        first is the draw; the rest are what to try where the scene does not allow it."""
        p = self._p()
        order = rng.choice(len(p), size=len(p), replace=False, p=p / p.sum())
        return [(self.threats[int(i)], float(p[int(i)])) for i in order]

    def draw_threats(self, rng: np.random.Generator) -> tuple[ThreatDraw, ...]:
        """:meth:`draw` as an episode spec carries it (``EpisodeSpec.threats``)."""
        draws = []
        for key, p in self.draw(rng):
            mode, maneuver = key.split(".")
            draws.append(
                ThreatDraw.model_validate({"relative_mode": mode, "maneuver": maneuver, "probability": p})
            )
        return tuple(draws)

    def update(self, threat: str, failure: bool) -> None:
        """One encounter of ``threat``; ``failure``: the ego failed it and could have avoided it."""
        if threat not in self.threats:
            raise ValueError(f"unknown threat {threat!r}; allowed: {list(self.threats)}")
        i = self.threats.index(threat)
        self.encounters *= self.discount
        self.failures *= self.discount
        self.encounters[i] += 1.0
        self.failures[i] += float(bool(failure))
        self.updates += 1

    def stats(self) -> dict[str, Any]:
        return {
            "threat_weights": {k: round(v, 4) for k, v in self.probabilities().items()},
            "threat_failure_rate": {
                k: round(float(r), 4) for k, r in zip(self.threats, self.rates(), strict=True)
            },
            "threat_updates": self.updates,
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "threats": list(self.threats),
            "encounters": self.encounters.tolist(),
            "failures": self.failures.tolist(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if list(state.get("threats", [])) != list(self.threats):
            raise ValueError(
                f"threat bandit state is for threats {state.get('threats')}; "
                f"this bandit has {list(self.threats)}"
            )
        encounters, failures = np.asarray(state["encounters"], float), np.asarray(state["failures"], float)
        if encounters.shape != self.encounters.shape or not all(
            math.isfinite(v) and v >= 0 for v in [*encounters, *failures]
        ):
            raise ValueError("threat bandit state holds counts of the wrong shape or sign")
        self.encounters, self.failures, self.updates = encounters, failures, int(state["updates"])
