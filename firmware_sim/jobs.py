"""Generator jobs on a device's virtual clock: one runner for every emulated device.

A *job* is a generator that does one command's work and says, at each
``yield``, what it waits for:

- a number ``dt`` (virtual seconds, >= 0): wake again ``dt`` later;
- a callable ``ready() -> bool``: wake once it returns True (checked every
  time the device calls ``JobRunner.poll``, i.e. after anything that could
  change it: a planner block finished, a cycle start, ...).

The job ends by returning (its ``return`` value is kept in ``result``). It
writes its own output (replies) as it goes; the runner knows nothing about
bytes. One job runs at a time; when it ends, ``next_job()`` (if given) may
supply the next one (a queue of received lines), which starts at once.

Devices own the clock: they pass ``now`` (virtual seconds) to `start` and
`poll`, and ask `wait_s(now)` how long until the job is due. Pure: no I/O,
no wall clock, no threads.
"""

from __future__ import annotations

from typing import Any, Callable, Generator, Union

__all__ = ["Job", "Wait", "JobRunner", "EPS_S", "done"]

#: What a job yields: seconds to wait, or a readiness test.
Wait = Union[float, Callable[[], bool]]
Job = Generator[Wait, None, Any]

EPS_S = 1e-9   # virtual-time tolerance (s): a wait this short does not stop the runner


class JobRunner:
    """Runs one generator job at a time (see the module docstring).

    ``next_job``: called when a job ends; returns the next job or None.
    """

    __slots__ = ("job", "due", "until", "result", "_next_job", "_running", "_cancelled")

    def __init__(self, next_job: Callable[[], Job | None] | None = None):
        self._next_job = next_job
        self.job: Job | None = None
        self.due = 0.0                               # virtual time the job wakes (number waits)
        self.until: Callable[[], bool] | None = None  # readiness test (callable waits)
        self.result: Any = None                      # the last finished job's return value
        self._running = False
        self._cancelled = False

    @property
    def busy(self) -> bool:
        """A job is running or waiting."""
        return self.job is not None

    def start(self, job: Job, now: float) -> None:
        """Make ``job`` the current one (none may be running) and run it as far as it goes."""
        if self.job is not None:
            raise RuntimeError("a job is already running")
        self.job = job
        self.due = now
        self.until = None
        self.poll(now)

    def poll(self, now: float) -> None:
        """Run the current job (and the ones after it) as far as they go at virtual time ``now``."""
        if self._running:
            return                                   # called from inside the job itself
        while self.job is not None:
            until = self.until
            if until is not None:
                if not until():
                    return
                self.until = None
            elif self.due > now + EPS_S:
                return
            self._running = True
            try:
                wait = next(self.job)
            except StopIteration as stop:
                self._running = False
                self.result = stop.value
                self._finish()
                continue
            finally:
                self._running = False
            if self._cancelled:
                self._finish()
                continue
            if callable(wait):
                self.until = wait
            else:
                self.due = now + float(wait)

    def wait_s(self, now: float) -> float | None:
        """Virtual seconds until the job is due; None if idle or waiting on a readiness test."""
        if self.job is None or self.until is not None:
            return None
        return max(0.0, self.due - now)

    def cancel(self) -> None:
        """Drop the current job without running the rest of it (an alarm or a reset).
        The queue (``next_job``) is not consulted. Safe to call from inside the job."""
        if self.job is None:
            return
        if self._running:
            self._cancelled = True                   # dropped when it next yields or returns
            return
        self.job.close()
        self.job = None
        self.until = None

    def _finish(self) -> None:
        cancelled = self._cancelled
        self._cancelled = False
        if cancelled and self.job is not None:
            self.job.close()
        self.job = None
        self.until = None
        if not cancelled and self._next_job is not None:
            nxt = self._next_job()
            if nxt is not None:
                self.job = nxt
                self.until = None
                # due unchanged: the next job starts at the current time


def done(result: Any = None) -> Job:
    """A job that has already finished (its output was written at once)."""
    return result
    yield  # pragma: no cover  (makes this a generator function)
