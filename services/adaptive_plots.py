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


def _ratio_name(ratio: float) -> str:
    return f"x{ratio:g}"


def adaptive_markdown(
    metrics: dict[str, list[dict[str, Any]]], summaries: dict[str, dict[str, Any]], out_dir: Path, link: str
) -> list[str]:
    """A report's section on what the adaptive parts did in each run that has them (``metrics``: a
    run's name -> its ``metrics.jsonl`` rows; ``summaries``: its ``summary.json``): a table of the
    ratio's path, the challenging share of the training episodes and the bandit's heaviest threats at
    the end, and one :func:`adaptive_curves` picture per run, ``<out_dir>/adaptive-<run>.png``, linked
    as ``<link>/adaptive-<run>.png``. Empty where no run logged either part."""
    adaptive = {name: [r for r in rows if RATIO_KEY in r] for name, rows in metrics.items()}
    adaptive = {name: rows for name, rows in adaptive.items() if rows}
    if not adaptive:
        return []
    lines = [
        "## The adaptive adversary over training",
        "",
        "What the adaptive parts chose in each run that has them (the learner's `schedule.*` rows in "
        "`metrics.jsonl`): the ratio R (normal episodes per challenging one; x1 = every other episode "
        "challenging), and the bandit's probability of drawing each threat (uniform = 1 / the number of "
        "threats).",
        "",
        "| run | R at start / end (range) | challenging share of training episodes "
        "| heaviest threats at the end |",
        "|---|---|---|---|",
    ]
    pictures = []
    for name, rows in adaptive.items():
        ratios = [float(r[RATIO_KEY]) for r in rows]
        episodes = summaries.get(name, {}).get("episodes", {})
        counts = {kind: int(episodes.get(kind, {}).get("episodes", 0)) for kind in ("challenging", "normal")}
        total = sum(counts.values())
        share = f"{counts['challenging'] / total:.0%} ({counts['challenging']} of {total})" if total else "—"
        last = rows[-1]
        weights = sorted(
            (
                (k.removeprefix(THREAT_PREFIX), float(v))
                for k, v in last.items()
                if k.startswith(THREAT_PREFIX)
            ),
            key=lambda kv: -kv[1],
        )
        heaviest = ", ".join(f"{threat} {p:.2f}" for threat, p in weights[:3]) if weights else "— (no bandit)"
        lines.append(
            f"| {name} | {_ratio_name(ratios[0])} / {_ratio_name(ratios[-1])} "
            f"({_ratio_name(min(ratios))}-{_ratio_name(max(ratios))}) | {share} | {heaviest} |"
        )
        picture = Path(out_dir) / f"adaptive-{name}.png"
        if adaptive_curves(rows, picture):
            pictures += [f"![{name}: the adaptive parts]({link}/{picture.name})", ""]
    return [*lines, "", *pictures]
