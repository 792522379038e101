"""The one progress reporter of sweep, calibrate and reproduce.

:class:`Progress` takes the engine's per-point callback (a ``rig.tally.Tally``, the counts
so far) and stage messages (:meth:`Progress.line`):

- on a terminal, a tqdm bar a sweep, advanced with ``update()`` by this session's
  measurements (a resumed sweep starts at ``initial``: what earlier sessions took is not
  a burst of this one's rate);
- when the stream is not a terminal (nohup, a pipe, a file), a plain line at most every
  ``every_s`` seconds (10 by default) and one when the sweep ends: measurements and rows
  so far, rig time and the ETA at this session's rate;
- ``quiet`` (the CLI's ``-q``) prints nothing at all.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

from analysis.durations import format_duration

__all__ = ["Progress", "eta_s"]


def eta_s(done: int, total: int, rows: int, elapsed_s: float) -> float | None:
    """Seconds to the end at this session's rate (``rows`` measured in ``elapsed_s``), or
    None before the first row."""
    if rows <= 0 or elapsed_s <= 0 or total <= 0:
        return None
    return max(0, total - done) * elapsed_s / rows


class Progress:
    """Progress on ``stream`` (default stderr): a tqdm bar on a terminal, plain lines at
    most every ``every_s`` seconds otherwise, nothing when ``quiet``."""

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None,
                 quiet: bool = False, every_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty()) if callable(isatty) else False
        self.tty = tty
        self.quiet = quiet
        self.every_s = every_s
        self._clock = clock
        self._bar = None
        self._name = ""
        self._t0 = clock()          # an unstarted sweep's rate counts from here
        self._last_line: float | None = None
        self._last = None           # the last tally seen (its counts for the closing line)
        self._printed = -1          # measurements_done of the last plain line
        self._measured = 0          # this session's measurements the bar has shown
        self._started = False

    @classmethod
    def for_args(cls, args, **kwargs) -> "Progress":
        """The reporter of a command run with the CLI's parsed ``args``: quiet under ``-q``
        (errors only on stderr), the one place that rule is read."""
        return cls(quiet=bool(getattr(args, "quiet", 0)), **kwargs)

    # -- stage messages ------------------------------------------------------------------

    def line(self, msg: str) -> None:
        """A stage message (above the bar on a terminal); nothing when quiet."""
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    # -- one sweep -----------------------------------------------------------------------

    def start(self, name: str = "", *, measurements: int | None = None, done: int = 0) -> None:
        """A sweep of ``measurements`` begins, ``done`` of them measured by earlier sessions.
        Optional: the first callback starts an unnamed sweep from the tally's totals."""
        self.close()
        self._name = name
        self._t0 = self._clock()
        self._last_line = None
        self._last = None
        self._printed = -1
        self._measured = 0
        self._started = True
        if self.tty and not self.quiet:
            from tqdm import tqdm
            self._bar = tqdm(total=measurements, initial=done, unit="meas", desc=name or None,
                             file=self.stream, dynamic_ncols=True, leave=True)

    def __call__(self, p) -> None:
        """The engine's progress callback (``rig.tally.Tally``)."""
        if self.quiet:
            return
        if not self._started:
            t0 = self._t0
            self.start(self._name, measurements=p.measurements_total,
                       done=p.measurements_done - p.rows)
            self._t0 = t0           # the first point's time is part of the rate
        self._last = p
        if self._bar is not None:
            if self._bar.total is None and p.measurements_total:
                self._bar.total = p.measurements_total
            measured = p.rows
            self._bar.set_postfix_str(f"pos {p.positions_done}/{p.positions_total} "
                                      f"rig {format_duration(p.rig_time_s)}", refresh=False)
            self._bar.update(measured - self._measured)
            self._measured = measured
            return
        now = self._clock()
        if self._last_line is None or now - self._last_line >= self.every_s:
            self._last_line = now
            self._print_line(p, now)

    def _print_line(self, p, now: float) -> None:
        self._printed = p.measurements_done
        eta = eta_s(p.measurements_done, p.measurements_total, p.rows, now - self._t0)
        name = f"{self._name}: " if self._name else ""
        print(f"  {name}{p.measurements_done}/{p.measurements_total} measurements "
              f"({p.rows} rows this session, {p.failed} failed), "
              f"positions {p.positions_done}/{p.positions_total}, "
              f"rig time {format_duration(p.rig_time_s)}, "
              f"ETA {format_duration(eta) if eta is not None else '-'}",
              file=self.stream, flush=True)

    def close(self) -> None:
        """End the sweep: close the bar, or print the last line when one is due."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif (self._last is not None and not self.quiet
              and self._last.measurements_done != self._printed):
            self._print_line(self._last, self._clock())
        self._last = None
        self._started = False
        self._last_line = None
        self._t0 = self._clock()
