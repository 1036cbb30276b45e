"""The adversary an experiment trained against: ``make analyze``'s summary, made at its commit.

>>> analyze_once(report_dir / name / "analyze", n=100)   # runs services.analyze unless it is there
>>> analyze_once(report_dir / name / "analyze", n=100, k=2)   # joint encounters (``make analyze K=2``)
>>> print(threat_markdown(report_dir / name / "analyze"))  # the report's section

A campaign's numbers belong to the adversary of its commit (the scripted planner changes between
commits), so the report carries that adversary's threat figures: conflict rates, avoidability, the
maneuver mix and the reference driver's crash rates, with the commit they were made at.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from proto.source import source_commit

SUMMARY = "summary.json"
PROVENANCE = "provenance.json"


def analyze_once(out: Path, n: int, backend: str = "scripted", k: int = 1) -> bool:
    """``make analyze N=n K=k`` into ``out`` where no summary is there yet; whether it ran."""
    if (out / SUMMARY).is_file():
        return False
    from services import analyze  # heavy (the env, the editor): only when it runs

    code = analyze.main(["--n", str(n), "--backend", backend, "--k", str(k), "--out", str(out)])
    if code != 0:
        raise RuntimeError(f"make analyze N={n} K={k} failed (exit {code}); see its output above")
    provenance = {"commit": source_commit(), "n": n, "backend": backend, "k": k}
    (out / PROVENANCE).write_text(json.dumps(provenance, indent=2) + "\n")
    return True


def _pct(value: Any) -> str:
    return f"{value:.0%}" if isinstance(value, int | float) else "—"


def threat_markdown(out: Path) -> str:
    """The section, or one line saying how to make it where ``out`` holds no summary."""
    path = out / SUMMARY
    if not path.is_file():
        return (
            "No `make analyze` summary at this experiment's commit yet "
            "(`make experiment ... ANALYZE=100` makes one before the first run).\n"
        )
    summary = json.loads(path.read_text())
    provenance = json.loads((out / PROVENANCE).read_text()) if (out / PROVENANCE).is_file() else {}
    original, edited = summary.get("original", {}), summary.get("edited", {})
    mix = summary.get("maneuvers", {})
    total = sum(mix.values()) or 1
    k = int(provenance.get("k", summary.get("k", 1)))
    joint = f" K={k}" if k > 1 else ""
    lines = [
        f"`make analyze N={provenance.get('n', summary.get('encounters'))}{joint}` at commit "
        f"{provenance.get('commit', 'unknown')} ({summary.get('encounters')} encounters, "
        f"`{provenance.get('backend', 'scripted')}` backend):",
        "",
        f"- Conflict rate (gap < 1 m or TTC < 1.5 s): edited {_pct(edited.get('conflict_rate'))}, "
        f"original T_base {_pct(original.get('conflict_rate'))}.",
        f"- Avoidable (an ego braking hard from the trigger frame comes through): "
        f"{_pct(edited.get('avoidable_share'))} of the edits.",
        "- Maneuver mix: " + ", ".join(f"{m} {c / total:.0%}" for m, c in sorted(mix.items())) + ".",
    ]
    if "reference.crash_rate.challenging" in summary:
        lines.append(
            f"- The reference driver ({summary.get('reference.driver', 'route follower')}): crash rate "
            f"{_pct(summary['reference.crash_rate.challenging'])} in challenging traffic, "
            f"{_pct(summary.get('reference.crash_rate.normal'))} in normal traffic, "
            f"{_pct(summary.get('reference.crash_rate.control_t_base'))} with the risky car on T_base."
        )
    if k > 1:  # joint encounters: the conflict and avoidable shares above are the joint plan's
        agents = summary.get("agents_per_encounter", {})
        counts = ", ".join(f"{size} in {count}" for size, count in sorted(agents.items()))
        contacts = edited.get("adversary_contacts")
        lines.append(
            f"- Joint encounters, up to {k} risky cars (the shares above are the joint plan's): "
            f"agents per encounter {counts or '—'}; "
            f"R1 alone in conflict {_pct(edited.get('r1_conflict_rate'))}; "
            f"{'—' if contacts is None else int(contacts)} T_finals with two adversaries in contact; "
            f"the reference driver's challenging crash rate "
            f"{_pct(summary.get('reference.crash_rate.challenging'))} against "
            f"{_pct(summary.get('reference.crash_rate.challenging_k1'))} at k = 1."
        )
    return "\n".join(lines) + "\n"
