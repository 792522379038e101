"""Faults the engine meets and what it does about each: one retry-and-recover loop and its policy.

Every exception a device can raise while a sweep runs is a *fault*: the policy
maps its type (and the device it came from) to a ``Rule``: an ``Action`` that
brings the rig back to a known state, the event written to ``events.jsonl``,
the ``Tally`` count it bumps, and whether the repeats already taken in the
failed attempt are kept. ``Recovery.attempt(step)`` runs a step (one point, or a
homing or clock read outside a point) and on a fault performs the rule's
action and runs the step again; a fault while recovering is one more recovery.
After ``budget`` recoveries it raises ``GaveUp``; a fault with action ``STOP``
(a port that did not come back) raises ``PortLost``. An exception the policy
does not name is not a fault of the rig: it propagates.

The shape follows bluesky's suspenders (a condition, and what to do before the
interrupted work resumes), reduced to what a gantry and a Droplet need.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, TypeVar

from rig.droplet import CommandRefused, UnknownCommand
from rig.result_line import ParseError
from rig.gantry import GrblAlarm, GrblError, GrblProtocolError, SoftLimitAlarm
from rig.link import LinkLost, LinkTimeout, PortGone

__all__ = ["EngineError", "PortLost", "GaveUp", "MissedSteps", "Action", "Rule", "Policy",
           "DEFAULT_POLICY", "Recovery", "tag"]

T = TypeVar("T")


class EngineError(RuntimeError):
    """The run cannot go on (recoveries exhausted outside a point, homing impossible).
    ``resume``: how to continue (where the data is, the command), set by the workflow that
    ran it; the command line prints it after the message and exits 1."""

    resume: str | None = None


class PortLost(EngineError):
    """A port vanished and did not come back within ``[timeouts] reconnect_s``: the run
    stops cleanly (status ``port_lost``) and can be resumed once the device is back."""


class GaveUp(EngineError):
    """``budget`` recoveries did not get a step through (``cause`` is the last fault)."""

    def __init__(self, where: str, recoveries: int, cause: BaseException):
        self.recoveries, self.cause = recoveries, cause
        super().__init__(f"{where}: gave up after {recoveries} recoveries ({cause})")


class MissedSteps(RuntimeError):
    """The encoder disagrees with the commanded X beyond the tolerance."""

    def __init__(self, cmd_x_mm: float, enc_x_mm: float, when: str):
        self.cmd_x_mm, self.enc_x_mm, self.when = cmd_x_mm, enc_x_mm, when
        super().__init__(f"missed steps {when}: X commanded {cmd_x_mm:.3f} mm, "
                         f"encoder {enc_x_mm:.3f} mm")


class Action(enum.Enum):
    """How the rig is brought back to a known state before the step is run again."""

    RETRY = "retry"           # nothing to recover: the pose is not in doubt
    HOME = "home"             # re-home the gantry (missed steps)
    RESET = "reset"           # soft-reset and home the gantry (alarm, timeout, garbled reply)
    UNLOCK = "unlock"         # soft-reset and $X: an alarm that kept the position (ALARM:2)
    RECONNECT = "reconnect"   # reopen the port that vanished (the gantry's too if it went), home
    STOP = "stop"             # stop the run cleanly (a port that did not come back)


@dataclass(frozen=True)
class Rule:
    """What one kind of fault does: the action, its event and count, and whether the repeats
    taken in the interrupted attempt are kept (they were taken at a pose the encoder verified)."""

    action: Action
    event: str
    count: str
    keep_rows: bool = False


@dataclass(frozen=True)
class Policy:
    """Rules keyed on ``(device, exception type)``; device ``None`` matches any device.

    The most specific class of the exception's MRO wins, and for one class a rule for the
    exception's device wins over the one for any device."""

    rules: Mapping[tuple[str | None, type[BaseException]], Rule]

    def rule_for(self, exc: BaseException) -> Rule | None:
        device = getattr(exc, "device", None)
        for klass in type(exc).__mro__:
            rule = self.rules.get((device, klass)) or self.rules.get((None, klass))
            if rule is not None:
                return rule
        return None


DEFAULT_POLICY = Policy({
    (None, PortGone): Rule(Action.STOP, "port_lost", "reconnects"),
    (None, LinkLost): Rule(Action.RECONNECT, "reconnect", "reconnects", keep_rows=True),
    (None, GrblAlarm): Rule(Action.RESET, "alarm", "alarms"),
    # a move line garbled into a target beyond the travel: refused before any motion
    (None, SoftLimitAlarm): Rule(Action.UNLOCK, "soft_limit_alarm", "alarms", keep_rows=True),
    (None, MissedSteps): Rule(Action.HOME, "missed_steps", "missed_steps"),
    (None, LinkTimeout): Rule(Action.RESET, "gantry_timeout", "timeouts"),
    (None, GrblProtocolError): Rule(Action.RESET, "gantry_garbled", "garbled_replies"),
    (None, GrblError): Rule(Action.RESET, "gantry_error", "garbled_replies"),
    # the Droplet's faults that reach the engine (most are one failed attempt inside
    # measure()): nothing to recover on the gantry, the point's pending repeats again
    ("droplet", LinkTimeout): Rule(Action.RETRY, "droplet_timeout", "timeouts", keep_rows=True),
    (None, ParseError): Rule(Action.RETRY, "droplet_garbled", "rejected_lines", keep_rows=True),
    (None, CommandRefused): Rule(Action.RETRY, "droplet_refused", "garbled_commands",
                                 keep_rows=True),
    (None, UnknownCommand): Rule(Action.RETRY, "droplet_garbled", "garbled_commands",
                                 keep_rows=True),
})


def tag(device: str, fn: Callable[..., T], *args: Any, **kw: Any) -> T:
    """``fn(*args, **kw)``, with any exception it raises tagged ``.device = device``."""
    try:
        return fn(*args, **kw)
    except Exception as exc:
        if getattr(exc, "device", None) is None:
            try:
                exc.device = device
            except AttributeError:   # an exception type with __slots__: leave it untagged
                pass
        raise


@dataclass
class Recovery:
    """The retry-and-recover loop over a gantry and a Droplet.

    ``perform`` does one rule's action (the engine's: it owns the devices, the store's event
    log and the tally); ``budget`` is ``[run] max_recoveries``."""

    perform: Callable[[Rule, BaseException, int], None]
    budget: int
    policy: Policy = field(default_factory=lambda: DEFAULT_POLICY)

    def attempt(self, step: Callable[[], T], *, point: int, where: str,
                on_fault: Callable[[BaseException, Rule], None] | None = None) -> T:
        """``step()``, recovering from each fault the policy names and running it again.

        `on_fault(exc, rule)` is called before each recovery (the engine keeps or drops the
        interrupted attempt's rows there). Raises PortLost, GaveUp, or what the policy does
        not name."""
        recoveries = 0
        pending: tuple[Rule, BaseException] | None = None
        while True:
            try:
                if pending is not None:   # inside the try: a fault while recovering is one more
                    self.perform(pending[0], pending[1], point)
                    pending = None
                return step()
            except Exception as exc:
                rule = self.policy.rule_for(exc)
                if rule is None:
                    raise
                if rule.action is Action.STOP:
                    raise PortLost(str(exc)) from exc
                recoveries += 1
                if recoveries > self.budget:
                    raise GaveUp(where, recoveries - 1, exc) from exc
                if on_fault is not None:
                    on_fault(exc, rule)
                pending = (rule, exc)
