"""Motion control (``motion_control.c``, ``jog.c``): lines, arcs, dwells, probing, syncs.

Each function is a job step used by firmware_sim.grbl.gcode with ``yield from``.
`line` and the others return True when done (the parser takes the target as its
new position), None when the controller was locked meanwhile (the line gets no
reply), or KEEP_POSITION / SYNC_POSITION for the probe cycle's outcomes.
"""

from __future__ import annotations

import math

from . import limits
from .report import Alarm, Status, probe_parameters

KEEP_POSITION = "keep"        # GC_UPDATE_POS_NONE
SYNC_POSITION = "sync"        # GC_UPDATE_POS_SYSTEM
N_ARC_CORRECTION = 12
ARC_ANGULAR_TRAVEL_EPSILON = 5e-7


def buffer_synchronize(g):
    """protocol_buffer_synchronize: start what is queued, wait until the planner is
    empty and no cycle runs."""
    g.auto_cycle_start()
    if not g.motion_done():
        yield g.motion_done
    return True


def accessory_sync(g):
    """spindle_sync / coolant_sync: a change waits for the moves before it (not in check mode)."""
    if not g.in_check_mode():
        yield from buffer_synchronize(g)


def wco_change(g):
    """system_flag_wco_change (FORCE_BUFFER_SYNC_DURING_WCO_CHANGE): sync, then WCO in the next report."""
    yield from buffer_synchronize(g)
    g.report_wco_counter = 0


def eeprom_write(g):
    """FORCE_BUFFER_SYNC_DURING_EEPROM_WRITE: writing coordinate data waits for the moves."""
    yield from buffer_synchronize(g)


def dwell(g, seconds: float):
    """mc_dwell (G4 P seconds): after the moves before it; nothing in check mode."""
    if g.in_check_mode():
        return
    yield from buffer_synchronize(g)
    if seconds > 0.0:
        yield seconds


def line(g, target, *, feed: float | None, inverse_time: bool = False, jog: bool = False,
         no_feed_override: bool = False):
    """mc_line to ``target`` (machine mm); ``feed`` mm/min, None for a rapid."""
    if g.settings.soft_limit_enable and g.state is not g.State.JOG:
        if limits.travel_exceeded(g, target):
            yield from limits.soft_limit(g)
            return None
    if g.in_check_mode():
        return True
    while g.planner.full():
        g.auto_cycle_start()
        yield g.planner_has_room
    g.buffer_line(target, feed=feed, inverse_time=inverse_time, jog=jog,
                  no_feed_override=no_feed_override or jog)
    return True


def jog_execute(g, target, feed: float):
    """jog_execute: a ``$J=`` move; error:15 when it leaves the travel (soft limits on)."""
    if g.settings.soft_limit_enable and limits.travel_exceeded(g, target):
        return Status.TRAVEL_EXCEEDED
    ok = yield from line(g, target, feed=feed, jog=True)
    if ok is None:
        return None
    g.gc.position = list(target)
    return Status.OK


def arc(g, target, position, offset, radius: float, axes, *, clockwise: bool, feed: float,
        inverse_time: bool):
    """mc_arc: the arc as chords within $12 (arc tolerance) of it."""
    axis_0, axis_1, axis_linear = axes
    pos = list(position)
    center_0 = pos[axis_0] + offset[axis_0]
    center_1 = pos[axis_1] + offset[axis_1]
    r_0, r_1 = -offset[axis_0], -offset[axis_1]
    rt_0, rt_1 = target[axis_0] - center_0, target[axis_1] - center_1
    angular = math.atan2(r_0 * rt_1 - r_1 * rt_0, r_0 * rt_0 + r_1 * rt_1)
    if clockwise:
        if angular >= -ARC_ANGULAR_TRAVEL_EPSILON:
            angular -= 2 * math.pi
    elif angular <= ARC_ANGULAR_TRAVEL_EPSILON:
        angular += 2 * math.pi
    tol = g.settings.arc_tolerance
    segments = int(math.floor(abs(0.5 * angular * radius) / math.sqrt(tol * (2 * radius - tol)))) \
        if tol > 0 and 2 * radius > tol else 0
    if segments:
        if inverse_time:
            feed *= segments
            inverse_time = False
        theta = angular / segments
        linear = (target[axis_linear] - pos[axis_linear]) / segments
        cos_t = 2.0 - theta * theta
        sin_t = theta * 0.16666667 * (cos_t + 4.0)
        cos_t *= 0.5
        count = 0
        for i in range(1, segments):
            if count < N_ARC_CORRECTION:
                r_i = r_0 * sin_t + r_1 * cos_t
                r_0 = r_0 * cos_t - r_1 * sin_t
                r_1 = r_i
                count += 1
            else:
                c, s = math.cos(i * theta), math.sin(i * theta)
                r_0 = -offset[axis_0] * c + offset[axis_1] * s
                r_1 = -offset[axis_0] * s - offset[axis_1] * c
                count = 0
            pos[axis_0] = center_0 + r_0
            pos[axis_1] = center_1 + r_1
            pos[axis_linear] += linear
            if not (yield from line(g, list(pos), feed=feed, inverse_time=inverse_time)):
                return None
    return (yield from line(g, target, feed=feed, inverse_time=inverse_time))


def probe_cycle(g, target, *, feed: float, inverse_time: bool, away: bool, no_error: bool):
    """mc_probe_cycle. This rig has no probe: the pin never closes, so G38.2 ends
    with ALARM:5, G38.3 without error, G38.4/G38.5 (away) see it "triggered" at
    once (ALARM:4). ``[PRB:...:0]`` follows a probe move."""
    if g.in_check_mode():
        return True
    if not (yield from buffer_synchronize(g)):
        return None
    g.gc.probe_succeeded = False
    if away:
        g.alarm(Alarm.PROBE_FAIL_INITIAL)
        return KEEP_POSITION
    if not (yield from line(g, target, feed=feed, inverse_time=inverse_time, no_feed_override=True)):
        return None
    g.auto_cycle_start()
    yield g.is_idle
    if no_error:
        g.gc.probe_position = g.mpos()
    else:
        g.alarm(Alarm.PROBE_FAIL_CONTACT)
    g.planner.reset()
    g.sync_positions()
    g.say(probe_parameters(g))
    return True
