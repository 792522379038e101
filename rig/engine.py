"""The run engine: home, move, verify the encoder, measure with retries, write rows, recover.

For each plan point: move (wait for Idle at the target), compare the encoder
with the commanded X (a disagreement beyond the tolerance is missed steps),
take the point's missing repeats (``rnb_n`` batches when the firmware has them),
check the encoder again, and hand the rows to the run store. A failed attempt
is the firmware's error line, a timeout, a rejected (corrupt, truncated,
checksum-failing) line, a command the Droplet did not get as sent, or a matrix
whose largest entry is background (< 7); a repeat gets up to 5 attempts
(column ``attempts``), after which its row is written ``failed`` with a null
matrix. Matrices that pass but look wrong (TX id not the expected one, or
row-sum bearing far from the rig's theta) are kept and flagged ``spurious``.

Every other fault (a lost port, an alarm, missed steps, a gantry timeout, a
garbled gantry reply) goes through one retry-and-recover loop
(``rig.recovery``): its policy says how the rig is brought back, then the point
is done again from the move. A point whose recoveries run out has its missing
repeats written ``failed`` and the sweep goes on; ``[run] max_points_given_up``
such points in a row stop the run (EngineError). A stop request (SIGINT)
finishes the current point and writes a clean stop.

Module map: device protocols in ``rig.protocols``, serial adapters in
``rig.serial_devices``, faults and the recovery loop in ``rig.recovery``, the
counter in ``rig.tally``, ports and run directories in ``rig.session``; each name
is imported from the module that defines it.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from analysis.errors import InputError
from rig.config import RigConfig
from rig.droplet import CommandRefused, RnbFailed
from rig.result_line import ParseError, RnbResult
from rig.gantry import GrblProtocolError, Status
from rig.kinematics import Kinematics, MachinePos, Placement, wrap_rad
from rig.link import LinkLost, LinkTimeout
from rig.plans import (PSI_DEG, RETRY_FRACTION, RETRY_SECONDS, SECONDS_PER_MATRIX, Plan, Point,
                       check_travel)
from rig.protocols import GantryDevice, RnbDevice
from rig.recovery import (Action, EngineError, GaveUp, MissedSteps, PortLost, Recovery, Rule,
                          tag)
from rig.runstore import INTENSITY_COLUMNS, N, RunStore
from rig.serial_devices import EchoMismatch, SerialDroplet, SerialGantry
from rig.tally import Tally

#: Result lines rejected in a row without a result line's shape (``rig.result_line.line_noise``:
#: another matrix size, checksums off, garbage) after which the Droplet is taken not to speak
#: the protocol the host expects. A rejected line with the right shape is line noise: it
#: proves the protocol and breaks the run of wrong shapes (at 1e-2 bytes garbled or lost,
#: a few in a hundred damaged lines lose their shape too, so 15 in a row is ~1e-20); noise
#: alone never stops a run (each repeat then fails on its own attempts).
MAX_REJECTED_IN_A_ROW = 15
CLOCK_READS = 3   # tries of the first clock read of a session
#: the chance a repeat may have of failing on line noise alone: the noisy-attempt budget is
#: the attempts that make (observed noise rate) ** budget this small
NOISE_FAIL_P = 1e-3
ENCODER_POLLS = 3   # status polls for a report with the encoder field before it is a fault


def _wants_checksums(droplet) -> bool:
    client = getattr(droplet, "client", None)
    return bool(getattr(client, "checksum", False))


@dataclass(kw_only=True)
class Engine:
    """Runs a plan on a gantry and an RX Droplet into a RunStore.

    `progress(tally)` is called after every point; `on_row(row)` with every row as it is
    stored (a copy: the columns of ``rig.runstore.BASE_SCHEMA`` plus the plan's metadata)."""

    gantry: GantryDevice
    droplet: RnbDevice
    store: RunStore
    config: RigConfig = field(default_factory=RigConfig)
    kin: Kinematics | None = None
    progress: Callable[[Tally], None] | None = None
    on_row: Callable[[dict[str, Any]], None] | None = None
    #: the emulated rig's virtual clock (``EmulatorHandle.clock``), read instead of the
    #: Droplet's ``sim_clock`` (which the 264557f console does not have)
    rig_clock: Callable[[], float | None] | None = None
    #: rig seconds this session may spend: a point whose predicted time would cross it is
    #: not started, and the run stops there (``stopped_by`` "budget", status interrupted)
    rig_time_limit_s: float | None = None
    #: where the last run of this process left the machine, on a gantry port kept open since
    #: (``rig.session.KeptGantry``): the start homes only if the controller disagrees (a
    #: reset that lost the position reports Alarm, or another position); None: home
    start_at: MachinePos | None = None

    def __post_init__(self) -> None:
        if self.kin is None:
            self.kin = Kinematics(self.config.mount, self.config.gantry.settings)
        self.tally = Tally()
        self.recovery = Recovery(perform=self._perform, budget=self.config.run.max_recoveries)
        self._last_clock: float | None = None   # the droplet clock read after the last batch
        self._stop = threading.Event()
        self._pos = self.kin.home
        self._rejected_in_a_row = 0
        self._noise_lines = 0
        self._last_rejected: BaseException | None = None
        self._last_refusal: str | None = None
        self._given_up_in_a_row = 0
        self._has_encoder = False
        self.stopped_by: str | None = None
        self._point_costs: list[tuple[int, float]] = []   # (matrices, rig s) of each point
        self._tries = 0          # measuring attempts this session
        self._noisy_tries = 0    # ... of them lost to line noise (a damaged line or echo)

    def request_stop(self) -> None:
        """Finish the current point, then stop cleanly."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    # -- recovery ------------------------------------------------------------
    @property
    def position(self) -> MachinePos:
        """Where the engine last placed the machine (home after a homing)."""
        return self._pos

    def _start_position(self) -> None:
        """Home at the start, unless ``start_at`` is known and the controller agrees: Idle at
        that position within half a step on every axis (then no time goes on homing)."""
        at = self.start_at
        if at is not None:
            st = tag("gantry", self.gantry.status)
            tol = [0.5 / self.kin.settings[100 + i] + 1e-3 for i in range(3)]
            if st.state == "Idle" and len(st.mpos) >= 3 and all(
                    abs(a - b) <= t for a, b, t in zip(st.mpos, at.as_tuple(), tol)):
                self.store.event("home_skipped", why="position kept from the last run",
                                 mpos=list(at.as_tuple()))
                self._pos = at
                return
        self._home("start")

    def _homed(self) -> None:
        self.tally.homings += 1
        self._pos = self.kin.home

    def _home(self, why: str) -> None:
        self.store.event("home", why=why)
        tag("gantry", self.gantry.home)
        self._homed()

    def _perform(self, rule: Rule, exc: BaseException, point: int) -> None:
        """Bring the rig back to a known state after `exc`, as `rule` says."""
        self.tally.add(rule.count)
        info: dict[str, Any] = {"point": point, "error": str(exc)}
        if isinstance(exc, MissedSteps):
            info.update(cmd_x_mm=exc.cmd_x_mm, enc_x_mm=exc.enc_x_mm, when=exc.when)
        self.store.event(rule.event, **info)
        r = self.config.timeouts.reconnect_s
        if rule.action is Action.RECONNECT:
            if getattr(exc, "device", "gantry") == "droplet":
                tag("droplet", self.droplet.reconnect, r)
                try:  # the gantry may have gone too (one USB hub): a status poll tells
                    tag("gantry", self.gantry.status)
                except LinkLost:
                    tag("gantry", self.gantry.reconnect, r)
                    self._home("reconnect")
                # else the gantry kept its port, its controller and its position: the
                # point's move (done again) is checked against the encoder as always
            else:
                tag("gantry", self.gantry.reconnect, r)
                self._home("reconnect")
        elif rule.action is Action.RESET:
            tag("gantry", self.gantry.recover)
            self._homed()
        elif rule.action is Action.UNLOCK:
            unlock = getattr(self.gantry, "unlock", None)
            if unlock is None:         # a gantry without it: the full reset
                tag("gantry", self.gantry.recover)
                self._homed()
            else:
                tag("gantry", unlock)
        elif rule.action is Action.HOME:
            self._home(rule.event.replace("_", " "))

    def _guard(self, point: int, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` outside a point (start homing, clock reads), recovering like a point
        does; EngineError (GaveUp) when the recoveries run out, PortLost when a port stays away."""
        return self.recovery.attempt(lambda: fn(*args), point=point,
                                     where=f"point {point}" if point >= 0 else "start")

    # -- moving --------------------------------------------------------------
    def _check_encoder(self, st: Status, place: Placement, when: str) -> Status:
        """`st`, or a fresh status when `st` lost the encoder field of a gantry that has one
        (a garbled field name); MissedSteps when the encoder disagrees with the command."""
        if st.enc_x_mm is None and self._has_encoder:
            for _ in range(ENCODER_POLLS):
                st = tag("gantry", self.gantry.status)
                if st.enc_x_mm is not None:
                    break
            else:
                raise GrblProtocolError(f"{ENCODER_POLLS} status reports without the encoder "
                                        f"field (last: {st.fields})")
        if st.enc_x_mm is None:
            return st
        if abs(st.enc_x_mm - place.machine.x_mm) > self.config.gantry.encoder_tolerance_mm:
            raise MissedSteps(place.machine.x_mm, st.enc_x_mm, when)
        return st

    def _move(self, place: Placement) -> Status:
        t = self.kin.move_time(self._pos, place.machine) * 1.5 + self.config.timeouts.move_margin_s
        st = tag("gantry", self.gantry.move, place.machine, timeout=t)
        self._pos = place.machine
        return self._check_encoder(st, place, "after the move")

    def _probe_encoder(self) -> None:
        """Whether the gantry reports an encoder (two polls: one garbled report is not proof)."""
        self._has_encoder = any(tag("gantry", self.gantry.status).enc_x_mm is not None
                                for _ in range(2))

    # -- measuring -----------------------------------------------------------
    def _spurious(self, res: RnbResult, place: Placement) -> bool:
        tx = self.config.measure.tx_id
        # ID-> 0: the 264557f rnb_c path never sets the id; IR sender ids are 8-bit
        if tx is not None and res.tx_id not in (0, tx, tx & 0xFF):
            return True
        s = res.L.sum(axis=1).astype(float)
        if s.sum() <= 0:
            return True
        ang = np.radians(PSI_DEG[: len(s)])
        bearing = math.atan2(float(s @ np.sin(ang)), float(s @ np.cos(ang)))
        off = abs(wrap_rad(bearing - place.real.theta))
        return math.degrees(off) > self.config.measure.spurious_bearing_deg

    def _row(self, pt: Point, place: Placement, st: Status | None, repeat: int, attempts: int,
             status: str, res: RnbResult | None, L: np.ndarray | None, spurious: bool,
             t_virtual: float | None, t_wall: float) -> dict[str, Any]:
        """One stored row; `st` None when no status was read (a point given up), `L` None
        for a failed row (its 36 intensity columns are null)."""
        m = place.machine
        enc = st.enc_x_mm if st is not None else None
        real = self.kin.pose_of(m.x_mm, m.y_deg, m.z_deg, enc)
        row: dict[str, Any] = {
            "point": pt.index, "repeat": repeat, "attempts": attempts, "status": status,
            "spurious": bool(spurious),
            "req_range_cm": pt.pose.range_cm, "req_theta_deg": math.degrees(pt.pose.theta) + 0.0,
            "req_phi_deg": math.degrees(pt.pose.phi) + 0.0,
            "range_cm": real.range_cm, "theta_deg": math.degrees(real.theta) + 0.0,
            "phi_deg": math.degrees(real.phi) + 0.0,
            "cmd_x_mm": m.x_mm, "cmd_y_deg": m.y_deg, "cmd_z_deg": m.z_deg,
            "cmd_x_steps": place.steps[0], "cmd_y_steps": place.steps[1],
            "cmd_z_steps": place.steps[2],
            "enc_x_mm": enc, "power": pt.power,
            "fw_range_cm": res.range_cm if res else None,
            "fw_bearing_deg": res.bearing_deg if res else None,
            "fw_heading_deg": res.heading_deg if res else None,
            "fw_id": res.tx_id if res else None,
            "t_virtual_s": t_virtual, "t_wall_s": t_wall,
        }
        if L is None:
            row.update(dict.fromkeys(INTENSITY_COLUMNS))
        else:
            row.update(zip(INTENSITY_COLUMNS, L.reshape(-1).tolist()))
        for k, v in pt.metadata.items():
            row.setdefault(k, v)
        return row

    def _count_failure(self, out: object) -> None:
        """Count one failed attempt by its cause; stop when the Droplet never answers right."""
        t = self.tally
        if isinstance(out, RnbResult):
            t.background += 1
        elif isinstance(out, RnbFailed):
            t.rnb_errors += 1
        elif isinstance(out, LinkTimeout):
            t.timeouts += 1
        elif isinstance(out, (EchoMismatch, CommandRefused)):
            t.garbled_commands += 1
        else:                                   # ParseError: a corrupt line, rejected
            t.rejected_lines += 1
            t.add(f"rejected_{getattr(out, 'cause', 'syntax')}")
        # one batch that broke is one line, though it fails every repeat it was for
        if isinstance(out, ParseError) and not isinstance(out, EchoMismatch) \
                and out is not self._last_rejected:
            self._last_rejected = out
            if getattr(out, "noise", False):
                self._noise_lines += 1
                self._rejected_in_a_row = 0
                return
            self._rejected_in_a_row += 1
            if self._rejected_in_a_row >= MAX_REJECTED_IN_A_ROW:
                noise = (f"; {self._noise_lines} damaged lines of the right shape before them "
                         f"(line noise)" if self._noise_lines else "")
                raise EngineError(f"{self._rejected_in_a_row} result lines in a row rejected, "
                                  f"none with a {N}x{N} result line's shape (last: {out})"
                                  f"{noise}: the Droplet does not answer in the protocol the "
                                  f"host expects (a {N}x{N} matrix"
                                  f"{', checksums' if _wants_checksums(self.droplet) else ''})")

    def _check_refusals(self, outcomes: list[Any]) -> None:
        """A refusal (``ERROR: bad argument``, ``no amplitude table``) of a garbled command is
        one failed attempt; the same refusal twice in a row is the device refusing the request
        itself (a power it has no table for): retrying cannot help, the run stops."""
        refused = [str(o) for o in outcomes if isinstance(o, CommandRefused)]
        if self._last_refusal is not None and self._last_refusal in refused:
            raise EngineError(f"the Droplet refuses the request: {self._last_refusal}")
        self._last_refusal = refused[0] if refused else None

    @staticmethod
    def _is_noise(out: object) -> bool:
        """A failed attempt that line noise explains: a damaged result line or echo, or the
        refusal of a garbled command (not an unheard request, a timeout or a firmware error)."""
        return isinstance(out, (ParseError, CommandRefused))

    def noisy_attempts_allowed(self) -> int:
        """Attempts lost to line noise a repeat may have on top of ``[measure] attempts``: from
        the session's noise rate q (attempts lost to noise over all attempts, with one of
        each added so a few attempts do not decide it), the n with q**n <= NOISE_FAIL_P, at
        least ``attempts`` and at most ``max_noisy_attempts``. A clean line keeps the old
        count; a line that damages most result lines gets the tries it needs to get one
        through, not a fixed count tuned to another noise level."""
        m = self.config.measure
        q = (self._noisy_tries + 1) / (self._tries + 2)
        need = math.ceil(math.log(NOISE_FAIL_P) / math.log(q)) if q < 1 else m.max_noisy_attempts
        return max(m.attempts, min(m.max_noisy_attempts, need))

    def _read_clock(self) -> float | None:
        """Virtual seconds (s): the emulated rig's clock when given, else the Droplet's
        ``sim_clock`` (None on hardware, where rig time is the wall clock)."""
        if self.rig_clock is not None:
            return self.rig_clock()
        return tag("droplet", self.droplet.clock)

    def _measure(self, pt: Point, place: Placement, st: Status, pending: list[int],
                 attempts: dict[int, int], rows: list[dict[str, Any]]) -> None:
        """Take matrices until every repeat in `pending` is ok or out of attempts."""
        mcfg = self.config.measure
        noisy = {rep: 0 for rep in pending}
        while pending:
            outcomes = tag("droplet", self.droplet.measure, len(pending), pt.power)
            t_wall = time.time()
            t_virtual = self._read_clock()
            self._last_clock = t_virtual
            self._check_refusals(outcomes)
            used = 0
            for rep, out in zip(list(pending), outcomes):
                used += 1
                attempts[rep] += 1
                self._tries += 1
                if isinstance(out, RnbResult):
                    self._rejected_in_a_row = 0
                if isinstance(out, RnbResult) and out.peak >= mcfg.background:
                    spur = self._spurious(out, place)
                    rows.append(self._row(pt, place, st, rep, attempts[rep], "ok", out, out.L,
                                          spur, t_virtual, t_wall))
                    pending.remove(rep)
                    continue
                self._count_failure(out)
                if self._is_noise(out):
                    self._noisy_tries += 1
                    noisy[rep] = noisy.get(rep, 0) + 1
                # line noise has its own budget: the other failures keep [measure] attempts
                if (attempts[rep] - noisy.get(rep, 0) >= mcfg.attempts
                        or noisy.get(rep, 0) >= self.noisy_attempts_allowed()):
                    rows.append(self._row(pt, place, st, rep, attempts[rep], "failed", None,
                                          None, False, t_virtual, t_wall))
                    pending.remove(rep)
            if used == 0:  # the device returned nothing: count an attempt for everyone
                for rep in list(pending):
                    attempts[rep] += 1
                    if attempts[rep] >= mcfg.attempts:
                        rows.append(self._row(pt, place, st, rep, attempts[rep], "failed", None,
                                              None, False, t_virtual, t_wall))
                        pending.remove(rep)

    def _do_point(self, pt: Point, place: Placement, todo: list[int]) -> list[dict[str, Any]]:
        """All rows for the `todo` repeats of one point, recovering as needed.

        The policy says which faults keep the repeats already taken (a vanished port: they
        were taken at a pose the encoder had verified) and which drop the interrupted
        attempt's rows (an alarm, missed steps, a gantry timeout: the pose is in doubt). When
        the recoveries run out, the repeats still missing are written ``failed``."""
        kept: list[dict[str, Any]] = []
        rows: list[dict[str, Any]] = []
        attempts = {r: 0 for r in todo}

        def missing() -> list[int]:
            have = {row["repeat"] for row in kept}
            return [r for r in todo if r not in have]

        def step() -> list[dict[str, Any]]:
            rows.clear()
            st = self._move(place)
            self._measure(pt, place, st, missing(), attempts, rows)
            after = tag("gantry", self.gantry.status)
            self._check_encoder(after, place, "after measuring")
            return kept + rows

        def on_fault(exc: BaseException, rule: Rule) -> None:
            if rule.keep_rows:
                kept.extend(rows)
            rows.clear()
            for r in missing():
                attempts[r] = 0

        try:
            out = self.recovery.attempt(step, point=pt.index, where=f"point {pt.index}",
                                        on_fault=on_fault)
            self._given_up_in_a_row = 0
        except GaveUp as exc:
            self.tally.points_given_up += 1
            self._given_up_in_a_row += 1
            self.store.event("point_given_up", point=pt.index, error=str(exc),
                             repeats=len(missing()))
            if self._given_up_in_a_row >= self.config.run.max_points_given_up:
                raise EngineError(f"{self._given_up_in_a_row} points in a row given up, "
                                  f"last: {exc}") from exc.cause
            t_wall = time.time()
            out = kept + [self._row(pt, place, None, r, max(1, attempts[r]), "failed", None,
                                    None, False, None, t_wall) for r in missing()]
        return sorted(out, key=lambda r: r["repeat"])

    # -- the run -------------------------------------------------------------
    def _would_cross_limit(self, place: Placement, repeats: int) -> bool:
        """Whether the next point could take this session's rig time past
        ``rig_time_limit_s``: its move, its matrices at the mean rig time a matrix of the
        points so far (the plan's estimate before any), and the largest excess any point so
        far had over that mean (a recovery, a homing: what one point can cost beyond it)."""
        if self.rig_time_limit_s is None:
            return False
        per = SECONDS_PER_MATRIX + RETRY_FRACTION * RETRY_SECONDS
        excess = 0.0
        if self._point_costs:
            n = sum(k for k, _ in self._point_costs)
            per = max(per, sum(t for _, t in self._point_costs) / n)
            excess = max(0.0, max(t - k * per for k, t in self._point_costs))
        move = self.kin.move_time(self._pos, place.machine)
        predicted = move + repeats * per + excess
        return self.tally.rig_time_s + predicted > self.rig_time_limit_s

    def run(self, plan: Plan) -> Tally:
        """Run `plan` (skipping the (point, repeat) pairs already in the store).

        Every point is checked against the travel first (InputError if any is out)."""
        check = check_travel(plan, self.kin)
        done = self.store.done_pairs()
        tally = self.tally
        tally.positions_total, tally.measurements_total = check.positions, check.measurements
        # what earlier sessions measured counts as done from the start (a progress bar's rate
        # is this session's own)
        tally.measurements_done = sum(1 for pt in plan.points() for r in range(pt.repeats)
                                      if (pt.index, r) in done)
        t0 = time.monotonic()
        clock0 = None
        for _ in range(CLOCK_READS):   # a garbled answer reads None, like a Droplet without one
            clock0 = self._guard(-1, self._read_clock)
            if clock0 is not None:
                break
        if clock0 is not None:   # a killed session's rig time: its rows' clock less this
            self.store.event("rig_clock", session=self.store.session, clock_s=clock0)
        if self.rig_time_limit_s is not None and self.rig_time_limit_s <= 0:
            self.stopped_by = "budget"
            self.request_stop()
            return tally
        self._guard(-1, self._start_position)
        self._guard(-1, self._probe_encoder)
        if self.rig_time_limit_s is not None and clock0 is not None:   # the homing counts
            clk = self._guard(-1, self._read_clock)
            if clk is not None:
                tally.rig_time_s = clk - clock0
                # from here on the session's rig time does not depend on where the gantry
                # began (lab.budget_account)
                self.store.event("rig_ready", session=self.store.session, clock_s=clk)
        rcfg = self.config.run
        for pt in plan.points():
            if self.stop_requested:
                break
            todo = [r for r in range(pt.repeats) if (pt.index, r) not in done]
            tally.point = pt.index
            if todo:
                place = self.kin.place(pt.pose)
                if self._would_cross_limit(place, len(todo)):
                    self.stopped_by = "budget"
                    self.request_stop()
                    break
                before = tally.rig_time_s
                self._last_clock = None
                for row in self._do_point(pt, place, todo):
                    self.store.add(row)
                    tally.count_row(row)
                    if self.on_row is not None:
                        self.on_row(dict(row))
                self.store.maybe_flush(rcfg.flush_rows, rcfg.flush_s)
                # the clock read after the point's last batch (no virtual time passes in the
                # status poll after it), else ask: one round trip a point saved
                clk = self._last_clock
                if clk is None and clock0 is not None:
                    clk = self._guard(pt.index, self._read_clock)
                if clk is not None:
                    if clock0 is None:     # the clock answered only now: rig time from here
                        clock0 = clk - tally.rig_time_s
                    tally.rig_time_s = clk - clock0
                    self._point_costs.append((len(todo), tally.rig_time_s - before))
            tally.positions_done += 1
            tally.reports_asked_again = getattr(self.gantry, "reports_asked_again", 0)
            tally.moves_sent_again = getattr(self.gantry, "moves_sent_again", 0)
            tally.holds_resumed = getattr(getattr(self.gantry, "client", None),
                                          "holds_resumed", 0)
            tally.repaired_lines = getattr(self.droplet, "repaired_lines", 0)
            tally.terminators_sent = getattr(self.droplet, "terminators_sent", 0)
            tally.echoes_damaged = getattr(self.droplet, "echoes_damaged", 0)
            tally.wall_s = time.monotonic() - t0
            if clock0 is None:
                tally.rig_time_s = tally.wall_s
            if self.progress is not None:
                self.progress(tally)
        self.store.flush()
        return tally



__all__ = ["Engine"]
