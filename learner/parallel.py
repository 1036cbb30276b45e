"""A second thread for the parts of an update that do not depend on each other.

The helper is one more thread of the learner process, free to run on the learner's cores and, where
``make train`` pinned the learner (``proto/cpus.py``), on the other services' cores too. It takes
one task at a time: one Q head's layers while the main thread does the other's
(``learner.manual_grad``), or the next replay batch while the current update runs
(``Learner.updates``). It pays where a core would otherwise idle: beside a CUDA learner, whose CPU
prepares the next batch while the GPU computes, and on a CPU stack whose actors leave their core
idle while they wait for the learner; where the actors need that core, the stack trains slower with
the helper than without (docs/learning.md, "The learner on the second core"). So on a CPU
``PARALLEL_UPDATE=auto`` measures both on the run itself (:class:`HelperProbe`). The loop reads::

    helper = UpdateHelper()
    task = helper.submit(lambda: head(1))   # the helper starts it when it wakes
    head(0)                                 # meanwhile, on this thread
    task.result()                           # runs it here if the helper has not started it; else waits

Help first: a task the helper has not started when its result is wanted runs on the caller's
thread, so a helper whose core is busy (the actors', the editor's) never stalls an update: the
update is then the single-threaded one, at its speed. Either thread runs the same torch ops on the
same tensors in the same order within a task (under the submitter's grad mode, which torch keeps
per thread), and the tasks write disjoint tensors, so the result is the single-threaded update's,
bit for bit (``tests/learner/test_parallel.py``). Torch releases the GIL inside every op, so the
two threads' kernels overlap. Where no helper thread runs (:class:`InlineHelper`), the vector update
lays both heads out as one batched product per layer instead (``VectorSACGradients.fused``), which
torch's intra-op threads share better: the same update to fp32 rounding.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import statistics
import threading
from collections.abc import Callable
from typing import Generic, Literal, TypeVar

import torch

log = logging.getLogger(__name__)
T = TypeVar("T")


class Task(Generic[T]):
    """One call, run once by whichever thread claims it first (:meth:`result` or the helper)."""

    def __init__(self, fn: Callable[[], T]) -> None:
        self._fn = fn
        self._grad_enabled = torch.is_grad_enabled()  # thread-local in torch: the submitter's mode
        self._claimed = threading.Lock()
        self._done = threading.Event()
        self._value: T | None = None
        self._error: BaseException | None = None

    def claim(self) -> bool:
        """True for the one thread that is to run the call."""
        return self._claimed.acquire(blocking=False)

    def run(self) -> None:
        try:
            with torch.set_grad_enabled(self._grad_enabled):
                self._value = self._fn()
        except BaseException as error:  # handed to the thread that wants the result
            self._error = error
        finally:
            self._done.set()

    def result(self) -> T:
        """The call's value: run here if nobody has started it, else wait for the thread that has."""
        if self.claim():
            self.run()
        else:
            self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value  # type: ignore[return-value]


def helper_cpus() -> set[int]:
    """Where the helper may run: the learner's own CPUs and, where the launcher pinned the learner,
    the CPUs outside them (the workers'); empty where the process may run anywhere already. Both
    sides, so that while the main thread waits for a task the helper can take its core."""
    if not hasattr(os, "sched_getaffinity"):
        return set()
    own = os.sched_getaffinity(0)
    every = set(range(os.cpu_count() or 1))
    return every if every - own else set()


class UpdateHelper:
    """One daemon thread that runs submitted :class:`Task` s in order; :meth:`close` ends it.

    ``cpus``: where the thread runs (its own affinity; the process's is unchanged); None =
    :func:`helper_cpus`."""

    def __init__(self, cpus: set[int] | None = None) -> None:
        self.cpus = helper_cpus() if cpus is None else cpus
        self.threads = torch.get_num_threads()
        self.ran = 0
        """Tasks this thread has run (the rest ran on the thread that wanted their result)."""
        self._tasks: queue.SimpleQueue[Task | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="learner-update-helper", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        # The learner's torch thread count for this thread's kernels too (OpenMP keeps it per thread).
        torch.set_num_threads(self.threads)
        if self.cpus:
            # pid 0 is this thread on Linux. A container's cpuset may forbid those CPUs: then the
            # helper shares the learner's, and the update runs mostly on the main thread (help first).
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self.cpus)
        while (task := self._tasks.get()) is not None:
            if task.claim():
                task.run()
                self.ran += 1

    def submit(self, fn: Callable[[], T]) -> Task[T]:
        task = Task(fn)
        self._tasks.put(task)
        return task

    def close(self) -> None:
        """End the thread once the tasks before this call have run, and wait for it: a thread
        still alive when the interpreter exits aborts it (torch's per-thread state)."""
        self._tasks.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=10)


class InlineHelper:
    """The single-threaded stand-in: :meth:`submit` returns a task that runs when its result is
    wanted, so the same update code runs serially (``PARALLEL_UPDATE=off``)."""

    def __init__(self) -> None:
        self.cpus: set[int] = set()
        self.ran = 0

    def submit(self, fn: Callable[[], T]) -> Task[T]:
        return Task(fn)

    def close(self) -> None:
        pass


Helper = UpdateHelper | InlineHelper


HelperMode = Literal["inline", "helper"]


class HelperProbe:
    """``PARALLEL_UPDATE=auto`` on a CPU: the helper thread or not, whichever trains this run faster
    on this machine, measured on the run's own phases. Both give the same updates to fp32 rounding
    (bit for bit where batched and per-head products agree, as MKL's do), so the choice changes the
    speed only, and it may change at any phase. The loop reads::

        probe = HelperProbe(UpdateHelper(), InlineHelper())
        while training:
            learner.use_helper(probe.helper_for_phase(time.monotonic(), learner.counters.env_steps))
            learner.train_phase()

    The first :data:`SETTLE_PHASES` phases run inline (the warm-up's backlog, when the actors wait
    whatever the learner does). Then windows of :data:`WINDOW_PHASES` phases alternate inline and
    helper, :data:`ROUNDS` of each. A window's rate is the env steps the actors delivered over the
    wall time from its first phase to the next window's first: the stack's own rate, so a helper
    that starves the actors of their core shows as a slower window at once. (Its updates would not:
    at UTD 1 a window can spend the steps the actors had queued within their policy-lag allowance
    during the window before.) The faster median wins where it beats the other
    by :data:`MARGIN`; else inline. After :data:`REPROBE_PHASES` phases on the choice the windows run
    again (the machine's load changes)."""

    SETTLE_PHASES = 8
    WINDOW_PHASES = 8
    """512 updates at the default 64 a phase: about 15 s at 35 updates/s."""
    ROUNDS = 3
    MARGIN = 1.03
    REPROBE_PHASES = 480
    """About 15 minutes at 35 updates/s."""

    def __init__(self, helper: Helper, inline: Helper) -> None:
        self.helpers: dict[HelperMode, Helper] = {"inline": inline, "helper": helper}
        self.chosen: HelperMode = "inline"
        self.rates: dict[HelperMode, list[float]] = {"inline": [], "helper": []}
        """The last probe's window rates (env steps per wall second), per mode."""
        self.decisions = 0
        self._phase = 0  # phases since this cycle began
        self._settle = self.SETTLE_PHASES
        self._window_start: tuple[float, int, HelperMode] | None = None

    @property
    def _probe_phases(self) -> int:
        return 2 * self.ROUNDS * self.WINDOW_PHASES

    def helper_for_phase(self, now: float, env_steps: int) -> Helper:
        """The helper the next phase runs with; ``now`` a monotonic clock, ``env_steps`` the env
        steps ingested so far."""
        at = self._phase - self._settle
        if at >= 0 and at % self.WINDOW_PHASES == 0 and at <= self._probe_phases:
            if at == 0:
                self.rates = {"inline": [], "helper": []}
            self._close_window(now, env_steps)
            if at < self._probe_phases:
                mode: HelperMode = "inline" if (at // self.WINDOW_PHASES) % 2 == 0 else "helper"
                self._window_start = (now, env_steps, mode)
            else:
                self._decide()
        mode = self._window_start[2] if self._window_start is not None else self.chosen  # open window
        self._phase += 1
        if self._phase - self._settle >= self._probe_phases + self.REPROBE_PHASES:
            self._phase, self._settle = 0, 0  # the next cycle's windows follow the choice directly
        return self.helpers[mode]

    def _close_window(self, now: float, env_steps: int) -> None:
        if self._window_start is None:
            return
        started, before, mode = self._window_start
        if now > started:
            self.rates[mode].append((env_steps - before) / (now - started))
        self._window_start = None

    def _decide(self) -> None:
        inline, helper = (statistics.median(self.rates[m] or [0.0]) for m in ("inline", "helper"))
        self.chosen = "helper" if helper > inline * self.MARGIN else "inline"
        self.decisions += 1
        log.info(
            "learner: update helper thread %s (probe medians: %.1f env steps/s with it, %.1f without)",
            "on" if self.chosen == "helper" else "off",
            helper,
            inline,
        )
