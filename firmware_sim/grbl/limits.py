"""Limits and homing (``limits.c``, ``mc_homing_cycle``): soft and hard limits, the homing cycle.

Homing (HOMING_CYCLE_0 = Z, then HOMING_CYCLE_1 = X and Y together) is timed,
not stepped: each axis seeks its home switch at $25, pulls off $27 and
re-approaches at $24 (N_HOMING_LOCATE_CYCLE = 1), then pulls off again, with
$26 ms of debounce after each switch event. An axis whose switch is not within
1.5 x its travel (HOMING_AXIS_SEARCH_SCALAR) fails the cycle with ALARM:9.
Afterwards the machine position is minus the pull-off on each axis (stock) or 0
(HOMING_FORCE_SET_ORIGIN). $23 (homing direction) is not modelled: the switches
are at the + end.
"""

from __future__ import annotations

from .config import HOMING_AXIS_SEARCH_SCALAR, N_AXIS
from .planner import lround
from .report import Alarm, Status

_EPS = 1e-9


def travel_exceeded(g, target) -> bool:
    """system_check_travel_limits: ``target`` (machine units) outside [-$13x, 0]
    (or [0, $13x] for a HOMING_FORCE_SET_ORIGIN axis homing toward -, $23)."""
    s = g.settings
    for i in range(N_AXIS):
        travel = s.max_travel[i]
        if g.build.homing_force_set_origin and s.homing_dir_mask & (1 << i):
            if target[i] < -_EPS or target[i] > travel + _EPS:
                return True
        elif target[i] > _EPS or target[i] < -travel - _EPS:
            return True
    return False


def soft_limit(g):
    """limits_soft_check after a violation: a running cycle is held to a stop first
    (position kept), then ALARM:2, a critical event: nothing more is answered until
    a reset. A job; the line that asked gets no reply."""
    g.soft_limit = True
    if g.state is g.State.CYCLE:
        g.feed_hold()
        yield g.is_idle
    g.critical_alarm(Alarm.SOFT_LIMIT)


def hard_limit(g, f: float) -> None:
    """A limit switch closed with $21 = 1 at fraction ``f`` of the running block:
    the motors stop at once (mc_reset), ALARM:1, critical."""
    g.stop_block_at(f)
    g.critical_alarm(Alarm.HARD_LIMIT)


def homing_cycle(g):
    """``$H``: mc_homing_cycle. A job returning OK (after the startup lines), or None
    when the cycle failed (ALARM:9, then the controller resets)."""
    s = g.settings
    g.state = g.State.HOMING
    # phase 1: how long each axis takes, or that it never finds its switch
    seek, locate = s.homing_seek_rate / 60.0, s.homing_feed_rate / 60.0
    pull, debounce = s.homing_pulloff, s.homing_debounce_delay / 1000.0
    actual = g.actual_position()
    hi = g.axes.hi
    times = []
    for i in range(N_AXIS):
        d = hi[i] - actual[i]
        if d > HOMING_AXIS_SEARCH_SCALAR * s.max_travel[i] + _EPS:
            times.append(None)
        else:
            times.append(d / seek + pull / seek + 2 * pull / locate + 3 * debounce)
    if times[2] is None:
        fail_after = HOMING_AXIS_SEARCH_SCALAR * s.max_travel[2] / seek
    elif times[0] is None or times[1] is None:
        search = [HOMING_AXIS_SEARCH_SCALAR * s.max_travel[i] / seek
                  for i in (0, 1) if times[i] is None]
        fail_after = times[2] + max(search)
    else:
        fail_after = None
    # phase 2: the cycle runs (nothing else is read meanwhile)
    if fail_after is not None:
        yield fail_after
        g.homing_failed(Alarm.HOMING_FAIL_APPROACH)
        return None
    yield times[2] + max(times[0], times[1])
    # phase 3: set the machine position, answer a status request made meanwhile
    # the final pull-off is a planned move of whole steps (Axes.pulled) from the switch
    origin = [0.0 if g.build.homing_force_set_origin else -pull] * N_AXIS
    steps = [lround(origin[i] * s.steps_per_mm[i]) for i in range(N_AXIS)]
    g.axes.set_position(steps, [hi[i] - g.axes.pulled[i] for i in range(N_AXIS)])
    g.sync_positions()
    if g.status_requested:
        g.status_requested = False
        g.send_status()
    g.state = g.State.IDLE
    # phase 4: the startup lines, then 'ok'
    yield from g.startup_job()
    return Status.OK
