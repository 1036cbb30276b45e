"""Adversary figures: the cost of post-processing one edit, and how much the edits threaten.

Post-processing: B-spline, sigmoid fusion and LQR, all stages on, over seeded realistic edits.

Threat (issue 11; :mod:`services.analyze` measures the same on 100 encounters): over ``ENCOUNTERS``
encounters on town-a with the scripted backend, the conflict rates of Original (``T_base``) and
Edited, Edited's median closest approach between footprints and its avoidable share, the maneuver
mix's largest share; over ``ROUTES`` routes, the crash rate of the reference driver (the env's
route follower, braking for its leader) in challenging vs normal episodes and the share of
challenging episodes with an edit for the reference driver. Engagement under a random policy, the
issue's share of challenging episodes with at least one edit (goal >= 90 %), is measured on its own
over ``ENGAGEMENT_EPISODES`` challenging episodes (each stops at its first edit, so they are cheap):
over 24 routes one missed episode moved it by 4 points (0.875 read as a miss), over 60 by 1.7.
``threat.engagement.episodes`` says that N. The encounters are 100, as the goals are stated; the
reference driver's routes are fewer than ``make analyze``'s, so that the suite fits in a few
minutes on 2 cores.

Joint threat (the multi-agent issue; ``make analyze N=100 K=2`` measures the same): the same
encounters and routes with two risky cars planted together (``threat_k2.*``): the joint plan's
conflict rate and avoidable share, adversaries in contact, T_finals beyond the motion limits, and
how much more often the reference driver crashes than at k = 1 on the same routes.
"""

from __future__ import annotations

import time

import numpy as np

from editor_service.postprocess import postprocess
from proto.edit import PostprocessStages, VehicleSpec, VehicleState
from services.analyze import GOALS, Scenes, collect, engagement_runs, figure_of, reference_runs, summarise
from services.analyze_joint import JOINT_GOALS

TARGETS = (
    {"postprocess_ms.p50": ("<=", 2.0), "resample_ms.p50": ("<=", 10.0)}
    | {f"threat.{key}": goal for key, goal in GOALS.items()}
    | {f"threat_k2.{key}": goal for key, goal in JOINT_GOALS.items()}
)

HORIZON = 40
FPS = 15.0
ENCOUNTERS = {False: 100, True: 12}
"""Encounters measured (full run, quick run): the issue's goals are stated over 100."""
ROUTES = {False: 24, True: 4}
"""Routes the reference driver drives four times (challenging, normal, control, random policy).
With no crash in normal traffic the crash ratio counts one (a lower bound): 24 routes let a 25 %
challenging crash rate show a ratio of 6."""
ENGAGEMENT_EPISODES = {False: 60, True: 8}
"""Challenging episodes a random policy drives for ``threat.engagement.edited_share.random``."""


def _edits(count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, VehicleState]]:
    """Seeded, realistic edits: a curved T_base at ~6 m/s, and T_edit = T_base with a lateral shift
    (lane change / encroachment), a speed change (brake / overtake) and waypoint jitter."""
    rng = np.random.default_rng(seed)
    t = np.arange(HORIZON) / FPS
    scenes = []
    for _ in range(count):
        speed = rng.uniform(4.0, 8.0)
        radius = rng.choice([-1.0, 1.0]) * rng.uniform(25.0, 300.0)
        heading = rng.uniform(-np.pi, np.pi)
        origin = rng.uniform(-500.0, 500.0, size=2)
        angle = speed * t / radius
        local = np.c_[radius * np.sin(angle), radius * (1.0 - np.cos(angle))]
        c, s = np.cos(heading), np.sin(heading)
        t_base = origin + local @ np.array([[c, s], [-s, c]])
        along = speed * t * rng.uniform(-0.4, 0.4) * t / t[-1]  # speed up or brake, progressively
        shift = rng.uniform(-3.5, 3.5) * np.clip(t / rng.uniform(1.0, 2.5), 0.0, 1.0)
        normal = np.array([-s, c])
        direction = np.array([c, s])
        t_edit = t_base + along[:, None] * direction + shift[:, None] * normal
        t_edit += rng.normal(0.0, 0.15, size=t_edit.shape)
        t_edit[0] = t_base[0]
        start = VehicleState(x=t_base[0, 0], y=t_base[0, 1], heading=heading, speed=speed)
        scenes.append((t_edit, t_base, start))
    return scenes


def _postprocess_rows(quick: bool) -> dict[str, float]:
    repetitions = 30 if quick else 200
    spec, stages = VehicleSpec(), PostprocessStages()
    scenes = _edits(repetitions)
    for t_edit, t_base, start in scenes[:5]:  # warm-up (imports, caches)
        postprocess(t_edit, t_base, start, spec, FPS, stages)
    times = []
    for t_edit, t_base, start in scenes:
        begin = time.perf_counter()
        postprocess(t_edit, t_base, start, spec, FPS, stages)
        times.append((time.perf_counter() - begin) * 1e3)
    return {
        "postprocess_ms.p50": float(np.percentile(times, 50)),
        "postprocess_ms.p99": float(np.percentile(times, 99)),
    }


def _resample_rows(quick: bool) -> dict[str, float]:
    """The CAT-style backend's candidate generation and pick, per request."""
    from editor_service.backends.resample import ResampleBackend
    from tests.editor_service.test_backends import make_request  # the tests' synthetic scene

    resample, request = ResampleBackend(), make_request("adjacent_left")
    resample.resample(request)  # warm-up
    times = []
    for _ in range(10 if quick else 50):
        begin = time.perf_counter()
        resample.resample(request)
        times.append((time.perf_counter() - begin) * 1e3)
    return {"resample_ms.p50": float(np.percentile(times, 50))}


def _threat_rows(quick: bool) -> dict[str, float]:
    scenes = Scenes("town-a", 0, "scripted")
    rows = collect(ENCOUNTERS[quick], scenes, progress=False)
    summary = summarise(rows, reference_runs(ROUTES[quick], scenes, progress=False))
    out = {f"threat.{key}": float(figure_of(summary, key)) for key in GOALS}
    engaged = engagement_runs(ENGAGEMENT_EPISODES[quick], "town-a", 0, "scripted", progress=False)
    out["threat.engagement.edited_share.random"] = float(np.mean(engaged))
    out["threat.engagement.episodes"] = float(len(engaged))
    out["threat.generated.conflict_rate"] = summary["generated"]["conflict_rate"]
    out["threat.edited.limit_touch_share"] = summary["edited"]["limit_touch_share"]
    out["threat.reference.crash_rate.normal"] = summary["reference.crash_rate.normal"]
    out["threat.encounters"] = float(summary["encounters"])
    return out


def _joint_threat_rows(quick: bool) -> dict[str, float]:
    scenes = Scenes("town-a", 0, "scripted", k=2)
    rows = collect(ENCOUNTERS[quick], scenes, progress=False)
    summary = summarise(rows, reference_runs(ROUTES[quick], scenes, progress=False), k=2)
    out = {f"threat_k2.{key}": float(figure_of(summary, key)) for key in JOINT_GOALS}
    out["threat_k2.reference.crash_rate.challenging"] = summary["reference.crash_rate.challenging"]
    out["threat_k2.two_agent_share"] = summary["agents_per_encounter"].get("2", 0) / summary["encounters"]
    out["threat_k2.encounters"] = float(summary["encounters"])
    return out


def run(quick: bool = False) -> dict[str, float]:
    return _postprocess_rows(quick) | _resample_rows(quick) | _threat_rows(quick) | _joint_threat_rows(quick)
