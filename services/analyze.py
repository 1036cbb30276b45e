"""Trajectory analysis (paper Sec. Empirical Analysis): Original vs Edited vs Generated, and the threat.

    python -m services.analyze --n 100        # make analyze N=100

For N encounters of challenging episodes (scripted backend by default) it compares ``T_base``
(Original), ``T_final`` in edit mode (Edited) and ``T_final`` in generate mode (Generated) on the
same scenes, against the ego's *realised* trajectory (the ego driven by the route follower without
braking for others, so that all three meet the same ego path):

- the threat (:mod:`proto.threat_measure`): closest approach between footprints, minimum
  time-to-collision, conflict rate (gap < 1 m or TTC < 1.5 s), overall and per maneuver;
- avoidability: the share of Edited encounters the same ego, braking as hard as it can
  (``max_deceleration``) from the trigger frame along its path, would have come through untouched;
- attack success as CAT reports it: the crash rate of a fixed reference ego, the env's
  rule-based route follower (:class:`actors.driver.RouteFollower`, braking for its leader), over N
  challenging vs N normal episodes on the same routes and traffic seeds (``REFERENCE_DURATION_S``
  each), and, as a control, the same challenging scenes with the risky agent replaying ``T_base``;
- engagement: the share of challenging episodes with an edit, for the reference driver and for a
  random policy;
- the maneuver mix, max |acceleration| and max |steering| (steering read off each trajectory's own
  heading and speed), the share of ``T_final``s touching a motion limit, endpoint dispersion and a
  2-D PCA embedding.

Each challenging episode's threat comes from the maneuver table's fixed weights (``--threats
table``), or from learned threat selection's draw at uniform weights (``--threats uniform``: a
:class:`services.threat_bandit.ThreatBandit` that has seen no outcome), so that the goals can be
checked under the bandit's draw too.

Joint encounters (``--k K``, ``make analyze K=2``): the env plants K risky agents per challenging
episode (``max_risky_agents``) and every figure is the joint plan's, grouped per joint maneuver
(``sudden_brake+cut_in_left``): an encounter is a conflict when any agent's trajectory is in
conflict with the ego, avoidable when the braking ego keeps clear of every agent
(:func:`proto.threat_measure.jointly_avoidable`; ``avoidable_with_steering_share`` also
lets it swerve within limits, its ``swerve=True``),
touches (exceeds) the motion limits when any agent's does, and its adversary contacts are the
pairs of agents whose trajectories' footprints touch. A co-agent the editor's answer has no entry
for drives itself on, so its trajectory is its ``T_base``. The reference driver's challenging crash
rate is measured at K and, on the same routes, at K = 1. The goals are :data:`GOALS` with
:data:`JOINT_GOALS` over them.

Writes ``summary.json``, ``figure.png`` (with the goals of :data:`GOALS` beside the figures) and
``edits.jsonl``, the edit-mode edits as the editor logs them (``make export LOG=<out>/edits.jsonl``
writes them as scenarios for other simulators).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
from tqdm import tqdm

import actors  # noqa: F401
from actors.driver import RouteFollower
from actors.town.layout import MAPS
from editor_service.backends import make_backend
from editor_service.pipeline import run_edit
from editor_service.postprocess import derive_kinematics, motion_limit_report
from editor_service.store import EditStore
from proto.edit import MAX_CO_AGENTS, EditRequest, EditResponse, Trajectory
from proto.episode import EpisodeSpec
from proto.logs import setup_logging
from proto.threat_measure import (
    avoidable_by_braking,
    threat,
)
from services.analyze_joint import JOINT_GOALS, co_final, headings_of, joint_figures, reference_k1
from services.serial import LocalEditSource
from services.threat_bandit import ThreatBandit

THREAT_SOURCES = ("table", "uniform")
"""Where a challenging episode's threat comes from: the maneuver table's fixed weights, or a
:class:`ThreatBandit` at uniform weights (learned threat selection before any outcome)."""

KINDS = ("original", "edited", "generated")

GOALS: dict[str, tuple[str, float]] = {
    "edited.conflict_rate": (">=", 0.60),
    "original.conflict_rate": ("<=", 0.10),
    "edited.min_gap_m.median": ("<=", 3.0),
    "reference.crash_rate.challenging": (">=", 0.25),
    "reference.crash_ratio": (">=", 5.0),
    "edited.avoidable_share": (">=", 0.70),
    "engagement.edited_share.reference": (">=", 0.90),
    "engagement.edited_share.random": (">=", 0.90),
    "maneuver.max_share": ("<=", 0.40),
}
"""Issue 11's goals over 100 encounters on town-a with the scripted backend: figure -> (op, bound)."""

REFERENCE_DURATION_S = 20.0
"""[s] Each reference-driver episode lasts this long (the encounter comes in its first seconds)."""
RANDOM_DURATION_S = 30.0
"""[s] Each random-policy episode lasts this long (a risky agent on a side road takes a while to
come down the road to an ego that stands still)."""
EPISODE_DURATION_S = 20.0
"""[s] Cap on the episodes that collect encounters."""


def meets(value: float, goal: tuple[str, float]) -> bool:
    op, bound = goal
    return {">=": value >= bound, "<=": value <= bound, ">": value > bound}[op]


class _BothModes(LocalEditSource):
    """Answers in edit mode and also records the generate-mode answer for the same scene."""

    def __init__(self, backend, store: EditStore | None = None) -> None:
        super().__init__(backend)
        self.scenes: dict[str, dict] = {}
        self.store = store
        """Where the edit-mode edits are logged (``edits.jsonl``, what ``make export --log`` reads)."""

    async def _run(self, request: EditRequest) -> EditResponse:
        edited = await run_edit(request, self.backend)
        if self.store is not None:
            self.store.add(request, edited, transport="analyze")
        generated = await run_edit(request.model_copy(update={"mode": "generate"}), self.backend)
        self.scenes[request.request_id] = {
            "request": request,
            "original": request.t_base,
            "edited": edited.response.t_final,
            "generated": generated.response.t_final,
            "status": (edited.response.status, generated.response.status),
            "co_agents": [
                {
                    "original": co.t_base,
                    "edited": co_final(edited.response, co),
                    "generated": co_final(generated.response, co),
                }
                for co in request.co_agents
            ],
        }
        return edited.response


def features(xy: np.ndarray, fps: float, heading: float) -> dict[str, float]:
    k = derive_kinematics(xy, fps, initial_heading=heading)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    length = float(steps.sum())
    d_heading = np.abs(np.diff(np.unwrap(k["heading"])))
    curvature = float(np.max(d_heading / np.maximum(steps, 1e-3))) if len(steps) else 0.0
    c, s = np.cos(heading), np.sin(heading)
    rel = xy[-1] - xy[0]
    return {
        "length_m": length,
        "avg_speed_ms": length / ((len(xy) - 1) / fps),
        "max_curvature": curvature,
        "end_forward_m": float(c * rel[0] + s * rel[1]),
        "end_left_m": float(-s * rel[0] + c * rel[1]),
        "max_abs_acc": float(np.max(np.abs(k["acceleration"]))),
    }


@dataclass(frozen=True)
class Scenes:
    """Where the encounters come from: a town, a seed, the editor backend, and the env's edit horizon
    [frames] and hazard radius [m]."""

    map_name: str = "town-a"
    seed: int = 0
    backend: str = "scripted"
    horizon: int = 60
    radius: float = 25.0
    threats: str = "table"
    """One of :data:`THREAT_SOURCES`: how each challenging episode's threat is drawn."""
    k: int = 1
    """Risky agents per encounter (the env's ``max_risky_agents``)."""

    def __post_init__(self) -> None:
        if self.threats not in THREAT_SOURCES:
            raise ValueError(f"threats {self.threats!r} is not known; allowed: {', '.join(THREAT_SOURCES)}")
        if not 1 <= self.k <= 1 + MAX_CO_AGENTS:
            raise ValueError(f"k={self.k} is invalid; allowed: an integer from 1 to {1 + MAX_CO_AGENTS}")

    def challenging(self, world, rng: np.random.Generator, draw_rng: np.random.Generator) -> EpisodeSpec:
        """A challenging episode of ``world`` from ``rng``; with ``threats`` uniform its threats are
        a :class:`ThreatBandit`'s draw from ``draw_rng`` (a stream of its own, so that the episodes
        are the table's otherwise)."""
        spec = world.random_episode(rng, "challenging")
        if self.threats == "table":
            return spec
        return spec.model_copy(update={"threats": ThreatBandit().draw_threats(draw_rng)})

    def env(self, duration: float, fusion: bool = True):
        """The town with these settings, episodes of ``duration`` s (``fusion``: the sigmoid stage)."""
        return gymnasium.make(
            "vilta/Town-v0",
            config={
                "map": self.map_name,
                "edit_horizon": self.horizon,
                "hazard_radius_m": self.radius,
                "postprocess_fusion": fusion,
                "duration": duration,
                "max_risky_agents": self.k,
            },
        )


def collect(
    n: int, scenes: Scenes, fusion: bool = True, progress: bool = True, edit_log: Path | None = None
) -> list[dict]:
    """N encounters (the first of N challenging episodes that have one), each measured three ways;
    with ``edit_log``, every edit-mode edit is logged there as the editor logs it."""
    env = scenes.env(EPISODE_DURATION_S, fusion)
    world = env.unwrapped
    seed = scenes.seed
    fps = world.config["simulation_frequency"]
    horizon = world.config["edit_horizon"]
    frames = fps // world.config["policy_frequency"]
    rng, draw_rng = np.random.default_rng(seed), np.random.default_rng([seed, 5])
    rows: list[dict] = []
    source = _BothModes(make_backend(scenes.backend), EditStore(log_path=edit_log) if edit_log else None)
    world.edit_source = source
    bar = tqdm(total=n, desc="encounters", unit="enc", disable=not progress)
    episode = 0
    while len(rows) < n and episode < 20 * n:
        episode += 1
        env.reset(seed=seed + episode, options={"episode": scenes.challenging(world, rng, draw_rng)})
        # A driver that does not brake for others: the three kinds meet the same ego path.
        driver = RouteFollower(world, keep_distance=False)
        ego_rows: list[tuple] | None = None
        info: dict = {}
        while True:
            before = len(world.adversary.events)
            _, _, terminated, truncated, info = env.step(driver.action())
            if ego_rows is None and len(world.adversary.events) > before:
                # The step that triggered: frame 0 is the trigger frame, then this step's frames.
                ego_rows = list(world.history[0])[-(frames + 1) :]
            elif ego_rows is not None:
                ego_rows.extend(list(world.history[0])[-frames:])
            if (ego_rows is not None and len(ego_rows) >= horizon) or terminated or truncated:
                break
        if ego_rows is None:
            continue  # no encounter in this episode
        # An episode that ended early (a crash) keeps the ego where it stopped: dropping it would
        # drop exactly the encounters that worked.
        ego_rows = ego_rows + [(*ego_rows[-1][:3], 0.0)] * (horizon - len(ego_rows))
        event = info["adversary_events"][0]
        scene = source.scenes[event["request_id"]]
        request: EditRequest = scene["request"]
        ego = np.array(ego_rows[:horizon])
        row = {
            "maneuver": event["joint_maneuver"] if scenes.k > 1 else event["maneuver"],
            "status": event["status"],
            "planned_mode": event["planned_mode"],
            "ego_travel_m": float(np.linalg.norm(ego[-1, :2] - ego[0, :2])),
        }
        for kind in KINDS:
            trajectory: Trajectory = scene[kind]
            xy = trajectory.xy()
            heading = headings_of(trajectory, request.risky.heading)
            f = features(xy, fps, request.risky.heading)
            f["min_distance_m"] = float(np.min(np.linalg.norm(xy - ego[:, :2], axis=1)))
            r1_threat = threat(ego[:, :2], ego[:, 2], xy, heading, fps)
            f |= r1_threat.as_dict()
            f["avoidable"] = avoidable_by_braking(
                ego[:, :2],
                float(ego[0, 2]),
                float(ego[0, 3]),
                world.config["max_deceleration"],
                xy,
                heading,
                fps,
            )
            report = motion_limit_report(
                trajectory, initial_heading=request.risky.heading, spec=request.risky_spec
            )
            f["max_abs_steer"] = float(report.peaks["max_abs_steer"])
            # Share of T_finals touching any dynamic limit (the LQR's limits, editor_service.postprocess).
            f["touches_limit"] = bool(report.touches_any)
            f["exceeds_limit"] = bool(report.exceeds_any)
            if scenes.k > 1:
                f |= joint_figures(
                    ego,
                    world.config["max_deceleration"],
                    fps,
                    request,
                    (xy, heading, report),
                    r1_threat,
                    scene,
                    kind,
                )
            row[kind] = f
        if scenes.k > 1:
            row["agents"] = event["agents"]
            row["co_status"] = [c["status"] for c in event["co_agents"]]
        rows.append(row)
        bar.update(1)
    bar.close()
    source.close()
    env.close()
    return rows


def _drive(
    env, world, policy: str, limit_s: float, rng: np.random.Generator, until_edit: bool = False
) -> dict:
    """One episode from its reset: the reference driver or a random policy, for ``limit_s`` of
    simulated time (or until the first edit, with ``until_edit``); its crash and encounters."""
    driver = RouteFollower(world)  # keep_distance=True: it brakes for its leader
    while True:
        action = (
            driver.action() if policy == "reference" else rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        )
        _, _, terminated, truncated, info = env.step(action)
        events = info["adversary_events"]
        edited = any(e["status"] == "edited" for e in events)
        if terminated or truncated or world.time >= limit_s - 1e-9 or (until_edit and edited):
            break
    return {
        "collided": bool(info["collided"]),
        "edited": edited,
        "encounters": len(events),
        "maneuver": events[0]["joint_maneuver"] if events else None,  # R1's alone for one agent
    }


def reference_runs(n: int, scenes: Scenes, progress: bool = True) -> list[dict]:
    """Per route: the reference driver in the challenging episode, in the normal one, and in the
    challenging one with the risky agent replaying ``T_base`` (the control); a random policy in the
    challenging one (engagement: it stops at the first edit, which is all engagement asks); with
    ``scenes.k`` > 1 also the reference driver in the challenging one with one risky agent."""
    env = scenes.env(max(REFERENCE_DURATION_S, RANDOM_DURATION_S))
    world = env.unwrapped
    seed = scenes.seed
    source = LocalEditSource(make_backend(scenes.backend))
    rng = np.random.default_rng([seed, 1])
    policy_rng, draw_rng = np.random.default_rng([seed, 2]), np.random.default_rng([seed, 6])
    out = []
    for k in tqdm(range(n), desc="reference episodes", unit="route", disable=not progress):
        spec = scenes.challenging(world, rng, draw_rng)
        row: dict = {}
        runs = [
            ("challenging", "challenging", source, "reference"),
            ("normal", "normal", source, "reference"),
            ("control", "challenging", None, "reference"),
            ("random", "challenging", source, "random"),
        ]
        if scenes.k > 1:  # the same route with one risky agent: what the further agents add
            runs.append(("challenging_k1", "challenging", source, "reference"))
        for name, kind, edit_source, policy in runs:
            world.edit_source = edit_source
            # the adversary reads the agent count at each reset
            world.config["max_risky_agents"] = 1 if name == "challenging_k1" else scenes.k
            env.reset(seed=seed + k, options={"episode": spec.model_copy(update={"kind": kind})})
            limit = REFERENCE_DURATION_S if policy == "reference" else RANDOM_DURATION_S
            row[name] = _drive(env, world, policy, limit, policy_rng, until_edit=policy == "random")
        out.append(row)
    source.close()
    env.close()
    return out


def engagement_runs(
    n: int,
    map_name: str,
    seed: int,
    backend_name: str,
    policy: str = "random",
    progress: bool = True,
    threats: str = "table",
) -> list[bool]:
    """Engagement alone: per challenging episode (``n`` routes), did ``policy`` meet an edit
    within ``RANDOM_DURATION_S``? Each episode stops at its first edit (cheap enough for large n)."""
    scenes = Scenes(map_name, seed, backend_name, threats=threats)
    env = scenes.env(RANDOM_DURATION_S)
    world = env.unwrapped
    world.edit_source = source = LocalEditSource(make_backend(backend_name))
    rng, policy_rng = np.random.default_rng([seed, 3]), np.random.default_rng([seed, 4])
    draw_rng = np.random.default_rng([seed, 7])
    out = []
    for k in tqdm(range(n), desc=f"engagement ({policy})", unit="episode", disable=not progress):
        env.reset(seed=seed + k, options={"episode": scenes.challenging(world, rng, draw_rng)})
        out.append(_drive(env, world, policy, RANDOM_DURATION_S, policy_rng, until_edit=True)["edited"])
    source.close()
    env.close()
    return out


def _rate(values: list[bool]) -> float:
    return float(np.mean(values)) if values else math.nan


def summarise(rows: list[dict], reference: list[dict] | None = None, k: int = 1) -> dict:
    """The figures of ``rows`` (and of the reference driver's ``reference`` runs) and their goals
    (:data:`GOALS`, with :data:`JOINT_GOALS` over them for ``k`` > 1)."""
    mix = Counter(r["maneuver"] for r in rows)
    summary: dict = {
        "encounters": len(rows),
        "maneuvers": dict(sorted(mix.items())),
        "maneuver.max_share": max(mix.values()) / len(rows),
        "edited_share_of_encounters": _rate([r["status"] == "edited" for r in rows]),
    }
    for kind in KINDS:
        values = {
            key: np.array([r[kind][key] for r in rows], dtype=float)
            for key in rows[0][kind]
            if key != "min_ttc_s"
        }
        ttc = np.array([r[kind]["min_ttc_s"] if r[kind]["min_ttc_s"] is not None else np.inf for r in rows])
        ends = np.stack([values["end_forward_m"], values["end_left_m"]], axis=1)
        summary[kind] = {
            "conflict_rate": float(values["conflict"].mean()),
            "min_gap_m.median": float(np.median(values["min_gap_m"])),
            "min_ttc_s.median": float(np.median(ttc)),
            "avoidable_share": float(values["avoidable"].mean()),
            "limit_touch_share": float(values["touches_limit"].mean()),
            "limit_exceed_share": float(values["exceeds_limit"].mean()),
            "min_distance_m.median": float(np.median(values["min_distance_m"])),
            "max_abs_acc.median": float(np.median(values["max_abs_acc"])),
            "max_abs_steer.median": float(np.median(values["max_abs_steer"])),
            "endpoint_dispersion_m": float(np.mean(np.linalg.norm(ends - ends.mean(axis=0), axis=1))),
        }
        if "adversary_contacts" in values:
            summary[kind] |= {
                "r1_conflict_rate": float(values["r1_conflict"].mean()),
                "avoidable_with_steering_share": float(values["avoidable_with_steering"].mean()),
                "agents_in_conflict.mean": float(values["agents_in_conflict"].mean()),
                "adversary_contacts": float(values["adversary_contacts"].sum()),
            }
    summary["per_maneuver"] = {
        m: {
            "count": c,
            **{
                f"{kind}.conflict_rate": _rate([r[kind]["conflict"] for r in rows if r["maneuver"] == m])
                for kind in KINDS
            },
            **{
                f"{kind}.min_gap_m.median": float(
                    np.median([r[kind]["min_gap_m"] for r in rows if r["maneuver"] == m])
                )
                for kind in KINDS
            },
            "edited.avoidable_share": _rate([r["edited"]["avoidable"] for r in rows if r["maneuver"] == m]),
            **(
                {
                    "edited.adversary_contacts": float(
                        sum(r["edited"]["adversary_contacts"] for r in rows if r["maneuver"] == m)
                    ),
                    "edited.limit_exceed_share": _rate(
                        [r["edited"]["exceeds_limit"] for r in rows if r["maneuver"] == m]
                    ),
                }
                if k > 1
                else {}
            ),
        }
        for m, c in sorted(mix.items())
    }
    o, e = summary["original"]["min_gap_m.median"], summary["edited"]["min_gap_m.median"]
    summary["edited_vs_original"] = {"median_min_gap_drop_m": o - e}
    if k > 1:
        summary["k"] = k
        summary["agents_per_encounter"] = dict(sorted(Counter(str(r["agents"]) for r in rows).items()))
    if reference:
        summary |= summarise_reference(reference)
    goals = GOALS | JOINT_GOALS if k > 1 else GOALS
    summary["goals"] = {
        key: {
            "value": figure_of(summary, key),
            "goal": f"{op} {bound:g}",
            "met": meets(figure_of(summary, key), (op, bound)),
        }
        for key, (op, bound) in goals.items()
        if figure_of(summary, key) is not None
    }
    return summary


def summarise_reference(reference: list[dict]) -> dict:
    n = len(reference)
    rates = {
        name: _rate([r[name]["collided"] for r in reference]) for name in ("challenging", "normal", "control")
    }
    by_maneuver: dict[str, list[bool]] = {}
    for r in reference:
        if r["challenging"]["maneuver"] is not None:
            by_maneuver.setdefault(r["challenging"]["maneuver"], []).append(r["challenging"]["collided"])
    return {
        "reference.driver": "actors.driver.RouteFollower(keep_distance=True), braking for its leader",
        "reference.episodes": n,
        "reference.crash_rate.challenging": rates["challenging"],
        "reference.crash_rate.normal": rates["normal"],
        "reference.crash_rate.control_t_base": rates["control"],
        # normal floored at one crash in n: a lower bound when normal traffic never crashed
        "reference.crash_ratio": rates["challenging"] / max(rates["normal"], 1.0 / n),
        "reference.crash_rate.per_maneuver": {m: _rate(v) for m, v in sorted(by_maneuver.items())},
        "engagement.edited_share.reference": _rate([r["challenging"]["edited"] for r in reference]),
        "engagement.edited_share.random": _rate([r["random"]["edited"] for r in reference]),
        "engagement.encounters_per_episode.max": max(r["challenging"]["encounters"] for r in reference),
    } | reference_k1(reference, rates["challenging"])


def figure_of(summary: dict, key: str) -> float | None:
    """``summary``'s figure for a :data:`GOALS` key (``edited.conflict_rate`` -> summary["edited"][...])."""
    if key in summary:
        return summary[key]
    head, _, rest = key.partition(".")
    return summary.get(head, {}).get(rest) if isinstance(summary.get(head), dict) else None


def goal_lines(summary: dict) -> list[str]:
    lines = []
    for key, g in summary["goals"].items():
        lines.append(f"{key:<36} {g['value']:8.3f}  goal {g['goal']:<7} {'ok' if g['met'] else 'MISSED'}")
    return lines


def main(argv: list[str] | None = None) -> int:
    setup_logging()  # the env's and the editor backends' diagnostics, as the services log them
    parser = argparse.ArgumentParser(prog="python -m services.analyze", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="encounters, and reference-driver routes")
    parser.add_argument("--reference", type=int, default=None, help="reference-driver routes (default: --n)")
    parser.add_argument("--map", default="town-a", choices=sorted(MAPS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="scripted")
    parser.add_argument("--horizon", type=int, default=60, help="edit horizon N [frames] (the env's default)")
    parser.add_argument("--radius", type=float, default=25.0, help="hazard circle radius [m]")
    parser.add_argument("--no-fusion", action="store_true", help="switch the sigmoid fusion stage off")
    parser.add_argument(
        "--threats",
        default="table",
        choices=THREAT_SOURCES,
        help="each challenging episode's threat: the maneuver table's weights, or a threat bandit's "
        "draw at uniform weights",
    )
    parser.add_argument(
        "--k", type=int, default=1, help="risky agents per encounter (joint encounters for k > 1)"
    )
    parser.add_argument("--out", default="reports/trajectory_analysis")
    args = parser.parse_args(argv)
    if args.n < 2:
        parser.error("--n must be at least 2")
    if not 1 <= args.k <= 1 + MAX_CO_AGENTS:
        parser.error(f"--k must be an integer from 1 to {1 + MAX_CO_AGENTS}")
    scenes = Scenes(args.map, args.seed, args.backend, args.horizon, args.radius, args.threats, args.k)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "edits.jsonl").unlink(missing_ok=True)  # this run's edits only
    rows = collect(args.n, scenes, fusion=not args.no_fusion, edit_log=out / "edits.jsonl")
    if len(rows) < 2:
        print("too few encounters happened; try another --seed", file=sys.stderr)
        return 1
    n_ref = args.n if args.reference is None else args.reference
    reference = reference_runs(n_ref, scenes) if n_ref else None
    summary = summarise(rows, reference, args.k)
    (out / "summary.json").write_text(
        json.dumps(summary | {"rows": rows, "reference_rows": reference}, indent=1)
    )
    from services.analyze_figure import figure  # matplotlib only here

    figure(rows, summary, out / "figure.png")
    for kind in KINDS:
        print(f"{kind:>10}: " + ", ".join(f"{k}={v:.2f}" for k, v in summary[kind].items()))
    print("maneuvers: " + ", ".join(f"{m}={c}" for m, c in summary["maneuvers"].items()))
    for m, p in summary["per_maneuver"].items():
        print(f"  {m:<20} " + ", ".join(f"{k}={v:.2f}" for k, v in p.items() if k != "count"))
    print("\n".join(goal_lines(summary)))
    print(
        f"wrote {out}/summary.json, figure.png and edits.jsonl (make export LOG={out}/edits.jsonl)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
