"""How one run's processes share this machine's CPUs: the learner's torch threads and its own cores.

Two processes must agree on these (the launcher that pins, the learner that sizes its thread pool),
so the rule lives here, once::

    threads = learner_threads(int(os.environ.get("TORCH_THREADS", 0)))   # 0 = half the cores
    split = cpu_split(threads, usable_cpus())    # ("0", "1") on 2 cores: learner | everyone else
    if split:                                    # None where pinning cannot leave both sides a core
        environ["LEARNER_CPUS"], environ["WORKER_CPUS"] = split

At UTD 1 the learner's gradient steps set the run's pace, so on a machine with few cores it gets
cores of its own: the actors, the editor, the router and the scheduler share the others. That is
what ``make train`` does by default (``PIN_CPUS=auto``, ``services.train``); the compose file's
``cpuset: ${LEARNER_CPUS:-}`` / ``${WORKER_CPUS:-}`` carries the split to ``services.up``, which
applies it with ``sched_setaffinity``, and to ``docker compose`` (empty = not pinned).
"""

from __future__ import annotations

import os
import re

_RANGE = re.compile(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?\Z")


def usable_cpus() -> list[int]:
    """The CPU ids this process may run on (its affinity, so a container's cpuset counts), sorted."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def learner_threads(torch_threads: int = 0) -> int:
    """The learner's torch intra-op threads: ``torch_threads``, or 0 = half the cores (at least 1),
    so that the actors, one thread each, have the other half."""
    return torch_threads or max(1, (os.cpu_count() or 2) // 2)


def parse_cpu_list(text: str) -> list[int]:
    """``"0-2,5"`` -> ``[0, 1, 2, 5]`` (the cpuset / taskset form); a ``ValueError`` names the fault."""
    cpus: set[int] = set()
    for part in text.split(","):
        match = _RANGE.match(part)
        if match is None:
            raise ValueError(f"CPU list {text!r}: {part.strip()!r} is not a CPU id or a range like 0-3")
        first, last = int(match[1]), int(match[2] if match[2] is not None else match[1])
        if last < first:
            raise ValueError(f"CPU list {text!r}: the range {first}-{last} runs backwards")
        cpus.update(range(first, last + 1))
    return sorted(cpus)


def format_cpu_list(cpus: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2,5"``, the inverse of :func:`parse_cpu_list`."""
    parts: list[str] = []
    ordered = sorted(set(cpus))
    start = 0
    for i in range(1, len(ordered) + 1):
        if i == len(ordered) or ordered[i] != ordered[i - 1] + 1:
            first, last = ordered[start], ordered[i - 1]
            parts.append(str(first) if first == last else f"{first}-{last}")
            start = i
    return ",".join(parts)


def cpu_split(threads: int, cpus: list[int]) -> tuple[str, str] | None:
    """(the learner's CPUs, everyone else's) as cpuset strings: the first ``threads`` CPUs for the
    learner, the rest for the others; ``None`` when that would leave either side without a CPU."""
    if threads < 1 or len(cpus) <= threads:
        return None
    return format_cpu_list(cpus[:threads]), format_cpu_list(cpus[threads:])
