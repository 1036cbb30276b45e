"""``make analyze``'s picture (``figure.png``): the three kinds' closest approaches, accelerations and
steering, their 2-D embedding, the conflict rate per maneuver, and the goals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.analyze import KINDS, goal_lines


def embedding(rows: list[dict]) -> tuple[np.ndarray, list[str]]:
    keys = ("length_m", "avg_speed_ms", "max_curvature", "end_forward_m", "end_left_m")
    points, labels = [], []
    for row in rows:
        for kind in KINDS:
            points.append([row[kind][k] for k in keys])
            labels.append(kind)
    x = np.array(points)
    x = (x - x.mean(axis=0)) / np.maximum(x.std(axis=0), 1e-9)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:2].T, labels


def figure(rows: list[dict], summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    colours = {"original": "tab:cyan", "edited": "tab:red", "generated": "tab:green"}
    for ax, key, title in (
        (axes[0, 0], "min_gap_m", "closest approach between footprints [m]"),
        (axes[0, 1], "max_abs_acc", "max |acceleration| [m/s²]"),
        (axes[1, 0], "max_abs_steer", "max |steering| from heading and speed [rad]"),
    ):
        ax.boxplot([[r[k][key] for r in rows] for k in KINDS], tick_labels=[k.title() for k in KINDS])
        ax.set_title(title)
    points, labels = embedding(rows)
    for kind in KINDS:
        mask = np.array(labels) == kind
        axes[1, 1].scatter(points[mask, 0], points[mask, 1], s=12, c=colours[kind], label=kind.title())
    axes[1, 1].set_title("2-D embedding (PCA of length, speed, curvature, endpoint)")
    axes[1, 1].legend()
    maneuvers = list(summary["per_maneuver"])
    x = np.arange(len(maneuvers))
    for i, kind in enumerate(KINDS):
        axes[0, 2].bar(
            x + (i - 1) * 0.27,
            [summary["per_maneuver"][m][f"{kind}.conflict_rate"] for m in maneuvers],
            0.27,
            color=colours[kind],
            label=kind.title(),
        )
    axes[0, 2].set_xticks(
        x, [f"{m}\n({summary['per_maneuver'][m]['count']})" for m in maneuvers], fontsize=7, rotation=30
    )
    axes[0, 2].set_title("conflict rate per maneuver (gap < 1 m or TTC < 1.5 s)")
    axes[0, 2].legend(fontsize=8)
    axes[1, 2].axis("off")
    axes[1, 2].text(
        0.0,
        1.0,
        "\n".join(["figure / value / goal", *goal_lines(summary)]),
        family="monospace",
        fontsize=7.5,
        va="top",
    )
    rates = {kind: summary[kind]["conflict_rate"] for kind in KINDS}
    fig.suptitle(
        f"{summary['encounters']} encounters; conflict rate Original {rates['original']:.0%}, "
        f"Edited {rates['edited']:.0%}, Generated {rates['generated']:.0%}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
