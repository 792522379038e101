"""One counter of a sweep session: progress (positions, measurements, times) and events by cause.

The engine updates one ``Tally`` as it goes; the progress callback receives it
after every point, ``stop.json`` and the ``session_end`` event store
``as_dict()``, and ``SweepResult`` carries it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["Tally", "EVENT_COUNTS"]


@dataclass
class Tally:
    """Counts so far in one session (times in seconds)."""

    positions_total: int = 0
    measurements_total: int = 0
    positions_done: int = 0        # this run's positions finished, counting earlier sessions'
    measurements_done: int = 0     # likewise (planned repeats already on disk count as done)
    rows: int = 0                  # rows this session wrote
    ok: int = 0
    failed: int = 0
    spurious: int = 0
    retries: int = 0               # attempts beyond the first, over this session's rows
    missed_steps: int = 0
    alarms: int = 0
    reconnects: int = 0
    homings: int = 0
    #: failed attempts by cause (each one was retried or ended in a failed row)
    rejected_lines: int = 0        # corrupt, truncated or checksum-failing lines: never accepted
    #: ... of them by cause: not the result line's syntax, a failed checksum, a printed
    #: estimate (bearing, heading, range) that is not its matrix's
    rejected_syntax: int = 0
    rejected_checksum: int = 0
    rejected_estimate: int = 0
    garbled_commands: int = 0      # a command the device did not get as sent (echo differs, refused)
    garbled_replies: int = 0       # a gantry reply that is not GRBL (a corrupt status report, error:N)
    rnb_errors: int = 0            # the firmware's own error lines (gave up hearing TX)
    timeouts: int = 0              # no line within the timeout
    background: int = 0            # a matrix whose largest entry is background (not heard)
    points_given_up: int = 0       # points whose recoveries ran out (their repeats written failed)
    #: gantry status reports garbled or lost and asked again (not failed attempts)
    reports_asked_again: int = 0
    moves_sent_again: int = 0      # gantry move lines garbled on the way and sent again
    holds_resumed: int = 0         # feed holds a byte flipped into '!' made, resumed with '~'
    repaired_lines: int = 0        # damaged result lines repaired and proven by their check
    terminators_sent: int = 0      # line ends sent again for a command whose end was lost
    echoes_damaged: int = 0        # Droplet command echoes garbled or missing (logged once a kind)
    rig_time_s: float = 0.0
    wall_s: float = 0.0
    point: int = -1                # the point last worked on

    def add(self, name: str, n: int = 1) -> None:
        """Count `n` more of the event `name` (a field of this class)."""
        setattr(self, name, getattr(self, name) + n)

    def count_row(self, row: dict) -> None:
        """Count one stored row (status, spurious flag, attempts)."""
        self.rows += 1
        self.measurements_done += 1
        self.retries += int(row["attempts"]) - 1
        if row["status"] == "ok":
            self.ok += 1
            self.spurious += bool(row["spurious"])
        else:
            self.failed += 1

    def noise_summary(self) -> str | None:
        """One line of what the serial lines did (None when they did nothing): result lines
        rejected by cause, lines repaired, commands and gantry replies garbled, and what
        was asked or sent again."""
        if not any((self.rejected_lines, self.repaired_lines, self.garbled_commands,
                    self.garbled_replies, self.reports_asked_again, self.moves_sent_again,
                    self.terminators_sent, self.echoes_damaged)):
            return None
        return (f"line noise: {self.rejected_lines} damaged result lines rejected "
                f"({self.rejected_syntax} syntax, {self.rejected_checksum} checksum, "
                f"{self.rejected_estimate} printed estimate), {self.repaired_lines} repaired "
                f"and proven, {self.garbled_commands} garbled commands, "
                f"{self.garbled_replies} garbled gantry replies, {self.reports_asked_again} "
                f"status reports asked again, {self.moves_sent_again} moves sent again, "
                f"{self.holds_resumed} feed holds resumed, "
                f"{self.terminators_sent} lost line ends sent again, "
                f"{self.echoes_damaged} damaged echoes")

    def as_dict(self) -> dict[str, int]:
        """The session's event counts (what stop.json and ``session_end`` record)."""
        return {k: getattr(self, k) for k in EVENT_COUNTS}


#: The event counts of a session (everything but progress and times).
EVENT_COUNTS = tuple(f.name for f in fields(Tally)
                     if f.name not in ("positions_total", "measurements_total", "positions_done",
                                       "measurements_done", "rig_time_s", "wall_s", "point"))
