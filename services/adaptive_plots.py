"""The adaptive parts over a training run: the ratio and the bandit's threat weights, from
``metrics.jsonl``.

>>> rows = [json.loads(line) for line in open("runs/<id>/metrics.jsonl")]
>>> adaptive_curves(rows, "runs/<id>/adaptive.png")      # False: the run logged neither

The learner logs ``schedule.ratio`` and ``schedule.threat_p.<relative mode>.<maneuver>`` per
training phase where learned threat selection or the adaptive ratio is on
(``proto.threats.adaptive_metrics``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

RATIO_KEY = "schedule.ratio"
THREAT_PREFIX = "schedule.threat_p."


def adaptive_curves(metrics_rows: Iterable[dict[str, Any]], out_png: str | Path) -> bool:
    """Plot R (normal episodes per challenging one) and each threat's probability against env steps
    into ``out_png``; False (and no file) where no row holds either."""
    rows = [r for r in metrics_rows if RATIO_KEY in r and "env_steps" in r]
    if not rows:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["env_steps"] for r in rows]
    threats = sorted({k.removeprefix(THREAT_PREFIX) for r in rows for k in r if k.startswith(THREAT_PREFIX)})
    panels = 2 if threats else 1
    fig, axes = plt.subplots(panels, 1, figsize=(9, 3.2 * panels), sharex=True, squeeze=False)
    ratio_ax = axes[0, 0]
    ratio_ax.step(steps, [r[RATIO_KEY] for r in rows], where="post", color="tab:red")
    ratio_ax.set_yscale("log", base=2)
    ratio_ax.set_yticks([1, 2, 4, 8, 16], ["x1", "x2", "x4", "x8", "x16"])
    ratio_ax.set_ylim(0.8, 20)
    ratio_ax.set_ylabel("ratio R (normal per challenging)")
    ratio_ax.set_title("adaptive ratio")
    ratio_ax.grid(alpha=0.3)
    if threats:
        weights_ax = axes[1, 0]
        for threat in threats:
            key = THREAT_PREFIX + threat
            points = [(r["env_steps"], r[key]) for r in rows if key in r]
            weights_ax.plot(*zip(*points, strict=True), label=threat.replace(".", ": "))
        weights_ax.axhline(1 / len(threats), color="grey", lw=0.8, ls=":", label="uniform")
        weights_ax.set_ylabel("probability")
        weights_ax.set_ylim(0, 1)
        weights_ax.set_title("learned threat selection: the bandit's weight per threat")
        weights_ax.legend(fontsize=7, ncol=2, loc="upper left")
        weights_ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("env steps")
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return True
