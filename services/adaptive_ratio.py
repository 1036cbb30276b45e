"""The adaptive ratio: the scheduler sets R (normal episodes per challenging one) from the ego's
recent outcomes, instead of the paper's hand-picked constant.

The controller, fed every ended episode::

    controller = RatioController(ratio=2)
    new = controller.observe("normal", route_completion=0.9, collided=False)   # None, or the new R

Every ``decide_every`` reported episodes, once it holds ``window`` normal episodes and at least
``min_challenging`` challenging ones, it reads

- ``rc``: the mean route completion of the last ``window`` normal episodes, and ``best``, the
  highest ``rc`` read so far (the running best);
- ``cr``: the crash rate of the last ``window`` challenging episodes;

and moves one rung on the ladder of doubling ratios (x1, x2, x4, x8, x16), within
``[ratio_min, ratio_max]``:

- ``rc < best - rc_margin`` (normal driving fell): R doubles, fewer challenging episodes;
- else, ``cr > crash_target`` (normal driving holds and the ego still crashes in challenging
  traffic): R halves, more challenging episodes;
- else (it holds and has learnt the challenging traffic): R stays.

The challenging share is ``1 / (R + 1)``: raising the share is halving R.
"""

from __future__ import annotations

from collections import deque
from typing import Any


class RatioController:
    """See the module docstring."""

    def __init__(
        self,
        ratio: int,
        *,
        ratio_min: int = 1,
        ratio_max: int = 16,
        rc_margin: float = 0.10,
        crash_target: float = 0.20,
        window: int = 30,
        min_challenging: int = 10,
        decide_every: int = 15,
    ) -> None:
        if not 1 <= ratio_min <= ratio_max:
            raise ValueError(
                f"adaptive ratio bounds [{ratio_min}, {ratio_max}] are invalid; allowed: 1 <= min <= max"
            )
        if not (0.0 <= rc_margin <= 1.0 and 0.0 <= crash_target <= 1.0):
            raise ValueError(
                f"rc_margin {rc_margin!r} and crash_target {crash_target!r} must both lie in [0, 1]"
            )
        if window < 1 or min_challenging < 1 or decide_every < 1:
            raise ValueError(
                f"window {window}, min_challenging {min_challenging} and decide_every {decide_every} "
                "must all be >= 1"
            )
        self.ratio_min, self.ratio_max = ratio_min, ratio_max
        self.ratio = min(max(int(ratio), ratio_min), ratio_max)
        self.rc_margin, self.crash_target = float(rc_margin), float(crash_target)
        self.window, self.min_challenging, self.decide_every = window, min_challenging, decide_every
        self.normal_rc: deque[float] = deque(maxlen=window)
        self.challenging_crash: deque[bool] = deque(maxlen=window)
        self.best_rc: float | None = None
        self.since_decision = 0
        self.decisions: dict[str, int] = {"raise_share": 0, "lower_share": 0, "hold": 0}
        self.last_reading: dict[str, float] = {}

    def observe(self, kind: str, route_completion: float, collided: bool) -> int | None:
        """One ended episode; the new R where this decision changes it, else None."""
        if kind == "challenging":
            self.challenging_crash.append(bool(collided))
        else:
            self.normal_rc.append(float(route_completion))
        self.since_decision += 1
        if self.since_decision < self.decide_every:
            return None
        if len(self.normal_rc) < self.window or len(self.challenging_crash) < self.min_challenging:
            return None
        self.since_decision = 0
        rc = sum(self.normal_rc) / len(self.normal_rc)
        cr = sum(self.challenging_crash) / len(self.challenging_crash)
        self.best_rc = rc if self.best_rc is None else max(self.best_rc, rc)
        self.last_reading = {"normal_rc": rc, "best_normal_rc": self.best_rc, "challenging_crash_rate": cr}
        before = self.ratio
        if rc < self.best_rc - self.rc_margin:
            self.ratio = min(self.ratio * 2, self.ratio_max)
            self.decisions["lower_share"] += 1
        elif cr > self.crash_target:
            self.ratio = max(self.ratio // 2, self.ratio_min)
            self.decisions["raise_share"] += 1
        else:
            self.decisions["hold"] += 1
        return self.ratio if self.ratio != before else None

    def set_ratio(self, ratio: int) -> None:
        """R set from outside (an operator's ``ratio`` message): the controller goes on from there."""
        self.ratio = min(max(int(ratio), self.ratio_min), self.ratio_max)

    def stats(self) -> dict[str, Any]:
        return {
            "ratio_bounds": [self.ratio_min, self.ratio_max],
            "ratio_decisions": dict(self.decisions),
            **{k: round(v, 4) for k, v in self.last_reading.items()},
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "ratio": self.ratio,
            "normal_rc": list(self.normal_rc),
            "challenging_crash": list(self.challenging_crash),
            "best_rc": self.best_rc,
            "since_decision": self.since_decision,
            "decisions": dict(self.decisions),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.set_ratio(int(state["ratio"]))
        self.normal_rc = deque((float(v) for v in state["normal_rc"]), maxlen=self.window)
        self.challenging_crash = deque((bool(v) for v in state["challenging_crash"]), maxlen=self.window)
        self.best_rc = None if state["best_rc"] is None else float(state["best_rc"])
        self.since_decision = int(state["since_decision"])
        self.decisions = {k: int(state["decisions"].get(k, 0)) for k in self.decisions}
