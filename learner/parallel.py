"""A second thread for the parts of an update that do not depend on each other.

The helper is one more thread of the learner process, free to run on the learner's cores and, where
``make train`` pinned the learner (``proto/cpus.py``), on the other services' cores too. It takes
one task at a time: one Q head's layers while the main thread does the other's
(``learner.manual_grad``), or the next replay batch while the current update runs
(``Learner.updates``). It pays where a core would otherwise idle: beside a CUDA learner, whose CPU
prepares the next batch while the GPU computes (``PARALLEL_UPDATE=auto``). On a 2-core CPU stack
the actors need that core, and the stack trained slower with the helper than without
(docs/learning.md, "Where the cores go"). The loop reads::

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
two threads' kernels overlap.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

import torch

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
