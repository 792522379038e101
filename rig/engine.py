"""The run engine: home, move, verify the encoder, measure with retries, write rows, recover.

For each plan point: move (wait for Idle at the target), compare the encoder
with the commanded X (a disagreement beyond the tolerance is missed steps:
record it, re-home, move again), take the point's missing repeats (``rnb_n``
batches when the firmware has them), check the encoder again, and hand the
rows to the run store. A failed attempt is the firmware's error line, a
timeout, a ParseError, or a matrix whose largest entry is background (< 7); a
repeat gets up to 5 attempts (column ``attempts``), after which its row is
written with status ``failed``. Matrices that pass but look wrong (TX id not
the expected one, or row-sum bearing far from the rig's theta) are kept and
flagged ``spurious``. A port that vanishes is reopened with backoff, a GRBL
alarm is cleared by a soft reset and homing; either way the point is done again
from the move (repeats already taken at a verified pose are kept). A stop
request (SIGINT) finishes the current point and writes a clean stop.

The devices are small runtime-checkable Protocols (GantryDevice, RnbDevice);
SerialGantry and SerialDroplet implement them over real serial links, and
tests use fakes.
"""

from __future__ import annotations

import contextlib
import math
import platform
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol, runtime_checkable

import numpy as np

from analysis.errors import InputError
from rig.config import RigConfig
from rig.droplet import CommandRefused, DropletClient, ParseError, RnbFailed, RnbResult, UnknownCommand
from rig.gantry import GrblAlarm, GrblClient, GrblError, GrblProtocolError, Status
from rig.kinematics import Kinematics, MachinePos, Placement, wrap_rad
from rig.link import Link, LinkLost, LinkTimeout, PortGone
from rig.plans import PSI_DEG, Plan, Point, dry_run, plan_from_params
from rig.runstore import INTENSITY_COLUMNS, RunStore


START_TRIES = 3   # handshakes (reset, $$, get_id, rnb_ck) before the rig is declared mute


class EngineError(RuntimeError):
    """The run cannot go on (recoveries exhausted, homing impossible)."""


class PortLost(EngineError):
    """A port vanished and did not come back within ``[timeouts] reconnect_s``: the run
    stops cleanly (status ``port_lost``) and can be resumed once the device is back."""


class MissedSteps(RuntimeError):
    """The encoder disagrees with the commanded X beyond the tolerance."""

    def __init__(self, cmd_x_mm: float, enc_x_mm: float, when: str):
        self.cmd_x_mm, self.enc_x_mm, self.when = cmd_x_mm, enc_x_mm, when
        super().__init__(f"missed steps {when}: X commanded {cmd_x_mm:.3f} mm, "
                         f"encoder {enc_x_mm:.3f} mm")


# -- device protocols ------------------------------------------------------------
@runtime_checkable
class GantryDevice(Protocol):
    """What the engine needs from the gantry (positions in mm / deg, times in wall s)."""

    def start(self) -> dict[str, Any]: ...          # reset, return identity {"banner", "build"}
    def settings(self) -> dict[int, float]: ...
    def home(self) -> None: ...
    def move(self, target: MachinePos, timeout: float) -> Status: ...  # returns at Idle
    def status(self) -> Status: ...
    def recover(self) -> None: ...                  # clear an alarm: reset + home
    def reconnect(self, total_s: float) -> None: ...


@runtime_checkable
class RnbDevice(Protocol):
    """What the engine needs from the RX Droplet."""

    def start(self) -> dict[str, Any]: ...          # identity {"id", "checksum", "clock"}
    def measure(self, count: int, power: int) -> list[RnbResult | Exception]: ...
    def clock(self) -> float | None: ...            # virtual seconds (None on hardware)
    def reconnect(self, total_s: float) -> None: ...


# -- serial implementations ------------------------------------------------------
class SerialGantry:
    """GantryDevice over a GRBL link."""

    def __init__(self, link: Link, config: RigConfig):
        t = config.timeouts
        self.client = GrblClient(link, line_timeout=t.line_s, reset_timeout=t.reset_s,
                                 poll_s=t.poll_s)
        self.home_s = t.home_s
        self.tol = (1e-3, 1e-3, 1e-3)

    def _set_tolerance(self, settings: dict[int, float]) -> None:
        kin = Kinematics(settings=settings)
        self.tol = tuple(0.5 / spu + 1e-3 for spu in kin.steps_per_unit)

    def start(self) -> dict[str, Any]:
        self.client.link.drain(quiet_s=0.1, max_s=1.0)  # a boot banner from before we opened
        banner = self.client.soft_reset()
        try:
            build = self.client.build_info()
        except GrblError:
            build = ""
        return {"banner": banner, "build": build}

    def settings(self) -> dict[int, float]:
        s = self.client.settings()
        self._set_tolerance(s)
        return s

    def home(self) -> None:
        self.client.home(timeout=self.home_s)

    def move(self, target: MachinePos, timeout: float) -> Status:
        self.client.move_to(*target.as_tuple())
        return self.client.wait_idle(target.as_tuple(), timeout=timeout, tol=self.tol)

    def status(self) -> Status:
        return self.client.status()

    def recover(self) -> None:
        self.client.soft_reset()
        self.home()

    def reconnect(self, total_s: float) -> None:
        self.client.link.reconnect(total_s)
        self.client.link.drain(quiet_s=0.1, max_s=1.0)
        self.client.soft_reset()


class SerialDroplet:
    """RnbDevice over the RX Droplet's console."""

    def __init__(self, link: Link, config: RigConfig):
        t, m = config.timeouts, config.measure
        self.client = DropletClient(link, line_timeout=t.line_s, measure_timeout=t.measure_s)
        self.use_batch = m.batch
        self.want_checksum = m.checksum
        self.max_batch = m.max_batch

    START_TRIES = 5   # a garbled or lost reply during the handshake is asked again

    def start(self) -> dict[str, Any]:
        tries = 0
        while True:
            self.client.resync_quick()
            try:
                ident = self.client.get_id()
                # a device that has checksums must end up with them on: a garbled
                # answer to rnb_ck is asked again, never taken for "not supported"
                ck = self.client.enable_checksum(True) if self.want_checksum else False
                clk = self.client.clock()
                return {"id": f"{ident:04X}", "checksum": ck, "clock": clk is not None}
            except (ParseError, LinkTimeout):
                tries += 1
                if tries >= self.START_TRIES:
                    raise

    def measure(self, count: int, power: int) -> list[RnbResult | Exception]:
        count = min(count, self.max_batch)
        out: list[RnbResult | Exception] = []
        if self.use_batch and self.client.has_batch is not False:
            try:
                for o in self.client.measure_batch(count, power):
                    out.append(o)
                return out
            except UnknownCommand:
                if out:
                    raise
            except (ParseError, LinkTimeout) as exc:
                self.client.resync()
                return out + [exc] * (count - len(out))
        for _ in range(count):
            try:
                out.append(self.client.measure(power))
            except RnbFailed as exc:
                out.append(exc)
            except (ParseError, LinkTimeout, UnknownCommand) as exc:
                out.append(exc)
                self.client.resync()
        return out

    def clock(self) -> float | None:
        try:
            return self.client.clock()
        except (ParseError, LinkTimeout):
            self.client.resync()
            return None

    def reconnect(self, total_s: float) -> None:
        self.client.link.reconnect(total_s)
        self.client.resync_quick()
        if self.client.checksum:   # a Droplet that rebooted has them off again
            for k in range(self.START_TRIES):
                try:
                    self.client.enable_checksum(True)
                    break
                except (ParseError, LinkTimeout) as exc:
                    if k == self.START_TRIES - 1:
                        raise LinkTimeout(f"droplet: no clean answer to rnb_ck 1 after the "
                                          f"reconnect ({exc})") from exc
                    self.client.resync_quick()


# -- progress --------------------------------------------------------------------
@dataclass
class Progress:
    """Counts so far (a progress callback gets this after every point)."""

    positions_total: int
    measurements_total: int
    positions_done: int = 0
    measurements_done: int = 0
    ok: int = 0
    failed: int = 0
    spurious: int = 0
    retries: int = 0
    rig_time_s: float = 0.0
    wall_s: float = 0.0
    point: int = -1


@dataclass
class Counts:
    """Events of one engine run (stored in stop.json)."""

    rows: int = 0
    ok: int = 0
    failed: int = 0
    spurious: int = 0
    retries: int = 0
    missed_steps: int = 0
    alarms: int = 0
    reconnects: int = 0
    homings: int = 0
    #: failed attempts by cause (each one was retried or ended in a failed row)
    rejected_lines: int = 0      # corrupt, truncated or checksum-failing lines: never accepted
    rnb_errors: int = 0          # the firmware's own error lines (gave up hearing TX)
    timeouts: int = 0            # no line within the timeout
    background: int = 0          # a matrix whose largest entry is background (not heard)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


# -- the engine ------------------------------------------------------------------
@dataclass
class Engine:
    """Runs a plan on a gantry and an RX Droplet into a RunStore."""

    gantry: GantryDevice
    droplet: RnbDevice
    store: RunStore
    config: RigConfig = field(default_factory=RigConfig)
    kin: Kinematics | None = None
    progress: Callable[[Progress], None] | None = None
    sleep: Callable[[float], None] = time.sleep

    def __post_init__(self) -> None:
        if self.kin is None:
            self.kin = Kinematics(self.config.mount, self.config.gantry.settings)
        self.counts = Counts()
        self._last_clock: float | None = None   # the droplet clock read after the last batch
        self._stop = threading.Event()
        self._pos = self.kin.home

    def request_stop(self) -> None:
        """Finish the current point, then stop cleanly."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    # -- device calls (a LinkLost is tagged with the device it came from) --------
    def _gantry_call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        try:
            return fn(*args, **kw)
        except LinkLost as exc:
            exc.device = "gantry"
            raise

    def _droplet_call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        try:
            return fn(*args, **kw)
        except LinkLost as exc:
            exc.device = "droplet"
            raise

    # -- recovery helpers ----------------------------------------------------
    def _home(self, why: str) -> None:
        self.store.event("home", why=why)
        self.gantry.home()
        self.counts.homings += 1
        self._pos = self.kin.home

    def _recover(self, exc: Exception, point: int) -> None:
        """Bring the rig back to a known state after `exc` (then the point is redone)."""
        r = self.config.timeouts.reconnect_s
        if isinstance(exc, LinkLost):
            self.counts.reconnects += 1
            self.store.event("reconnect", point=point, error=str(exc))
            if getattr(exc, "device", "gantry") == "droplet":
                self.droplet.reconnect(r)
                try:  # the gantry may have gone too (one USB hub): a status poll tells
                    self.gantry.status()
                except LinkLost:
                    self.gantry.reconnect(r)
            else:
                self.gantry.reconnect(r)
            self._home("reconnect")
        elif isinstance(exc, GrblAlarm):
            self.counts.alarms += 1
            self.store.event("alarm", point=point, error=str(exc))
            self.gantry.recover()
            self.counts.homings += 1
            self._pos = self.kin.home
        elif isinstance(exc, MissedSteps):
            self.counts.missed_steps += 1
            self.store.event("missed_steps", point=point, cmd_x_mm=exc.cmd_x_mm,
                             enc_x_mm=exc.enc_x_mm, when=exc.when)
            self._home("missed steps")
        elif isinstance(exc, LinkTimeout):
            self.store.event("gantry_timeout", point=point, error=str(exc))
            self.gantry.recover()
            self.counts.homings += 1
            self._pos = self.kin.home

    def _check_encoder(self, st: Status, place: Placement, when: str) -> None:
        if st.enc_x_mm is None:
            return
        if abs(st.enc_x_mm - place.machine.x_mm) > self.config.gantry.encoder_tolerance_mm:
            raise MissedSteps(place.machine.x_mm, st.enc_x_mm, when)

    def _move(self, place: Placement) -> Status:
        t = self.kin.move_time(self._pos, place.machine) * 1.5 + self.config.timeouts.move_margin_s
        st = self._gantry_call(self.gantry.move, place.machine, timeout=t)
        self._pos = place.machine
        self._check_encoder(st, place, "after the move")
        return st

    # -- measuring -----------------------------------------------------------
    def _spurious(self, res: RnbResult, place: Placement) -> bool:
        tx = self.config.measure.tx_id
        if tx is not None and res.tx_id != tx:
            return True
        s = res.L.sum(axis=1).astype(float)
        if s.sum() <= 0:
            return True
        ang = np.radians(PSI_DEG[: len(s)])
        bearing = math.atan2(float(s @ np.sin(ang)), float(s @ np.cos(ang)))
        off = abs(wrap_rad(bearing - place.real.theta))
        return math.degrees(off) > self.config.measure.spurious_bearing_deg

    def _row(self, pt: Point, place: Placement, st: Status, repeat: int, attempts: int,
             status: str, res: RnbResult | None, L: np.ndarray | None, spurious: bool,
             t_virtual: float | None, t_wall: float) -> dict[str, Any]:
        m = place.machine
        enc = st.enc_x_mm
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
        mat = L if L is not None else np.zeros((6, 6), dtype=np.int64)
        for c, v in zip(INTENSITY_COLUMNS, mat.reshape(-1).tolist()):
            row[c] = v
        for k, v in pt.metadata.items():
            row.setdefault(k, v)
        return row

    def _measure(self, pt: Point, place: Placement, st: Status, pending: list[int],
                 attempts: dict[int, int], last_L: dict[int, np.ndarray],
                 rows: list[dict[str, Any]]) -> None:
        """Take matrices until every repeat in `pending` is ok or out of attempts."""
        mcfg = self.config.measure
        while pending:
            outcomes = self._droplet_call(self.droplet.measure, len(pending), pt.power)
            t_wall = time.time()
            t_virtual = self._droplet_call(self.droplet.clock)
            self._last_clock = t_virtual
            used = 0
            for rep, out in zip(list(pending), outcomes):
                used += 1
                attempts[rep] += 1
                good = isinstance(out, RnbResult) and out.peak >= mcfg.background
                if isinstance(out, RnbResult):
                    last_L[rep] = out.L
                if not good:
                    self._count_failure(out)
                if good:
                    spur = self._spurious(out, place)
                    rows.append(self._row(pt, place, st, rep, attempts[rep], "ok", out, out.L,
                                          spur, t_virtual, t_wall))
                    pending.remove(rep)
                elif attempts[rep] >= mcfg.attempts:
                    rows.append(self._row(pt, place, st, rep, attempts[rep], "failed", None,
                                          last_L.get(rep), False, t_virtual, t_wall))
                    pending.remove(rep)
            if used == 0:  # the device returned nothing: count an attempt for everyone
                for rep in list(pending):
                    attempts[rep] += 1
                    if attempts[rep] >= mcfg.attempts:
                        rows.append(self._row(pt, place, st, rep, attempts[rep], "failed", None,
                                              last_L.get(rep), False, t_virtual, t_wall))
                        pending.remove(rep)

    def _do_point(self, pt: Point, place: Placement, todo: list[int]) -> list[dict[str, Any]]:
        """All rows for the `todo` repeats of one point, recovering as needed.

        After a vanished port the repeats already taken are kept (they were taken at a pose
        the encoder had verified); after an alarm, missed steps or a gantry timeout the
        pose is in doubt and this attempt's rows are dropped."""
        kept: list[dict[str, Any]] = []
        attempts = {r: 0 for r in todo}
        last_L: dict[int, np.ndarray] = {}
        recoveries = 0
        to_recover: Exception | None = None
        while True:
            have = {row["repeat"] for row in kept}
            pending = [r for r in todo if r not in have]
            rows: list[dict[str, Any]] = []
            try:
                if to_recover is not None:   # inside the try: a fault while recovering
                    self._recover(to_recover, pt.index)   # is one more recovery
                    to_recover = None
                st = self._move(place)
                self._measure(pt, place, st, pending, attempts, last_L, rows)
                after = self._gantry_call(self.gantry.status)
                self._check_encoder(after, place, "after measuring")
                kept += rows
                return sorted(kept, key=lambda r: r["repeat"])
            except PortGone as exc:
                raise PortLost(str(exc)) from exc
            except (LinkLost, GrblAlarm, MissedSteps, LinkTimeout) as exc:
                if isinstance(exc, LinkLost):
                    kept += rows
                recoveries += 1
                if recoveries > self.config.run.max_recoveries:
                    raise EngineError(f"point {pt.index}: gave up after {recoveries - 1} "
                                      f"recoveries ({exc})") from exc
                have = {row["repeat"] for row in kept}
                for r in todo:
                    if r not in have:
                        attempts[r] = 0
                to_recover = exc

    def _guard(self, point: int, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` outside a point (start homing, clock reads), recovering from a lost
        port, an alarm or a timeout like a point does (PortLost when a port stays away)."""
        recoveries = 0
        to_recover: Exception | None = None
        while True:
            try:
                if to_recover is not None:
                    self._recover(to_recover, point)
                    to_recover = None
                return fn(*args)
            except PortGone as exc:
                raise PortLost(str(exc)) from exc
            except (LinkLost, GrblAlarm, MissedSteps, LinkTimeout) as exc:
                recoveries += 1
                if recoveries > self.config.run.max_recoveries:
                    raise EngineError(f"gave up after {recoveries - 1} recoveries ({exc})") from exc
                to_recover = exc

    # -- the run -------------------------------------------------------------
    def run(self, plan: Plan) -> Counts:
        """Run `plan` (skipping the (point, repeat) pairs already in the store).

        Every point is checked against the travel first (InputError if any is out)."""
        check = dry_run(plan, self.kin)
        if check.violations:
            i, msg = check.violations[0]
            raise InputError(f"plan {plan.name!r}: {len(check.violations)} point(s) out of "
                             f"travel, first: point {i}: {msg}")
        done = self.store.done_pairs()
        prog = Progress(positions_total=check.positions, measurements_total=check.measurements)
        self.last_progress = prog        # also when the run stops with an error
        t0 = time.monotonic()
        clock0 = self._guard(-1, self._droplet_call, self.droplet.clock)
        self._guard(-1, self._home, "start")
        rcfg = self.config.run
        for pt in plan.points():
            if self.stop_requested:
                break
            todo = [r for r in range(pt.repeats) if (pt.index, r) not in done]
            prog.point = pt.index
            if todo:
                place = self.kin.place(pt.pose)
                self._last_clock = None
                for row in self._do_point(pt, place, todo):
                    self.store.add(row)
                    self._count(row, prog)
                self.store.maybe_flush(rcfg.flush_rows, rcfg.flush_s)
                # the clock read after the point's last batch (no virtual time passes in the
                # status poll after it), else ask: one round trip a point saved
                clk = self._last_clock
                if clk is None and clock0 is not None:
                    clk = self._guard(pt.index, self._droplet_call, self.droplet.clock)
                if clk is not None:
                    prog.rig_time_s = clk - clock0
            prog.measurements_done += pt.repeats - len(todo)
            prog.positions_done += 1
            prog.wall_s = time.monotonic() - t0
            if clock0 is None:
                prog.rig_time_s = prog.wall_s
            if self.progress is not None:
                self.progress(prog)
        self.store.flush()
        self.last_progress = prog
        return self.counts

    def _count_failure(self, out: object) -> None:
        """Count one failed attempt by its cause."""
        c = self.counts
        if isinstance(out, RnbResult):
            c.background += 1
        elif isinstance(out, RnbFailed):
            c.rnb_errors += 1
        elif isinstance(out, LinkTimeout):
            c.timeouts += 1
        else:                                   # ParseError: a corrupt line, rejected
            c.rejected_lines += 1

    def _count(self, row: dict[str, Any], prog: Progress) -> None:
        c = self.counts
        c.rows += 1
        c.retries += row["attempts"] - 1
        prog.retries += row["attempts"] - 1
        prog.measurements_done += 1
        if row["status"] == "ok":
            c.ok += 1
            prog.ok += 1
            if row["spurious"]:
                c.spurious += 1
                prog.spurious += 1
        else:
            c.failed += 1
            prog.failed += 1


# -- orchestration: ports in, run directory out --------------------------------
@dataclass
class SweepResult:
    """What run_sweep did: the run directory, how it ended, and the counts of this session."""

    run_dir: Path
    status: str              # "complete", "interrupted" or "error"
    counts: Counts
    progress: Progress | None


def versions() -> dict[str, str]:
    """Versions of this toolchain, Python and the libraries that touch the data."""
    out = {"python": platform.python_version()}
    for dist in ("droplet-rig", "numpy", "pandas", "pyarrow", "pyserial"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


@contextlib.contextmanager
def _stop_on_sigint(engine: Engine, enabled: bool) -> Iterator[None]:
    """First Ctrl-C: finish the current point and stop cleanly; second: abort."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if engine.stop_requested:
            raise KeyboardInterrupt
        engine.request_stop()
        print("droplet-rig: stopping after the current point (Ctrl-C again to abort)",
              file=sys.stderr, flush=True)

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def run_sweep(plan: Plan | None, gantry_port: str, droplet_port: str, out_dir: str | Path, *,
              config: RigConfig | None = None, seed: int | None = None,
              progress: Callable[[Progress], None] | None = None, resume: bool = False,
              extra: dict[str, Any] | None = None, handle_sigint: bool = True,
              opener: Callable[[str], Any] | None = None) -> SweepResult:
    """Run `plan` on the rig behind two serial ports into the run directory `out_dir`.

    With `resume`, `out_dir` is an existing run: its plan and configuration come from
    start.json (`plan` may be None; if given, its name must match) and the (point, repeat)
    pairs on disk are skipped. A new `out_dir` must not exist. Bad input raises InputError
    before anything is written; a run that cannot go on raises EngineError after writing
    stop.json with status "error".
    """
    from rig.config import config_from_snapshot
    from rig.runstore import read_start

    out = Path(out_dir)
    start: dict[str, Any] | None = None
    if resume:
        start = read_start(out)
        try:
            stored = plan_from_params(start["plan"]["name"], start["plan"]["params"])
        except (KeyError, TypeError):
            raise InputError(f"{out}/start.json: no plan recorded") from None
        if plan is not None and plan.name != stored.name:
            raise InputError(f"{out} is a {stored.name!r} run, not {plan.name!r}")
        plan = stored
        if config is None:
            config = config_from_snapshot(start.get("config", {}))
    else:
        if plan is None:
            raise InputError("no plan given")
        if out.exists():
            raise InputError(f"{out}: already exists (use --resume {out} to continue a run)")
        if not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such directory")
    config = config or RigConfig()

    glink = Link(gantry_port, opener=opener, name="gantry")
    try:
        dlink = Link(droplet_port, opener=opener, name="droplet")
    except BaseException:
        glink.close()
        raise
    store: RunStore | None = None
    engine: Engine | None = None
    status = "error"
    error: str | None = None
    t0 = time.monotonic()
    try:
        gantry = SerialGantry(glink, config)
        droplet = SerialDroplet(dlink, config)
        tries = 0
        while True:   # the handshake, asked again after a garbled reply or a lost port
            try:
                gid = gantry.start()
                config = config.with_settings(gantry.settings())
                did = droplet.start()
                break
            except PortGone as exc:
                raise PortLost(str(exc)) from exc
            except (LinkLost, LinkTimeout, GrblError, GrblAlarm, GrblProtocolError,
                    ParseError) as exc:
                tries += 1
                if tries >= START_TRIES:
                    raise EngineError(f"the rig did not answer as expected: {exc}") from exc
                if isinstance(exc, LinkLost):
                    for link in (glink, dlink):
                        try:
                            link.reconnect(config.timeouts.reconnect_s)
                        except PortGone as gone:
                            raise PortLost(str(gone)) from gone
        devices = {"gantry": {"port": gantry_port, **gid}, "droplet": {"port": droplet_port, **did}}
        kin = Kinematics(config.mount, config.gantry.settings,
                         origin_at_home=gantry.client.origin_at_home)
        check = dry_run(plan, kin)
        if check.violations:
            i, msg = check.violations[0]
            raise InputError(f"plan {plan.name!r}: {len(check.violations)} point(s) out of "
                             f"travel, first: point {i}: {msg}")
        if resume:
            store = RunStore.open(out)
            store.event("resume", devices=devices, done=len(store.done_pairs()))
            store.event("session_start", resume=True)
        else:
            store = RunStore.create(out, {
                "format": 1,
                "plan": {"name": plan.name, "params": plan.params},
                "positions": check.positions, "measurements": check.measurements,
                "config": config.snapshot(), "seed": seed, "versions": versions(),
                "devices": devices, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                **(extra or {}),
            })
            store.event("session_start", resume=False)
        engine = Engine(gantry, droplet, store, config, kin, progress)
        with _stop_on_sigint(engine, handle_sigint):
            engine.run(plan)
        status = "interrupted" if engine.stop_requested else "complete"
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    except PortLost as exc:
        status, error = "port_lost", str(exc)
        raise
    except EngineError as exc:
        error = str(exc)
        raise
    except (LinkLost, LinkTimeout, GrblError, GrblAlarm, CommandRefused) as exc:
        error = str(exc)
        raise EngineError(str(exc)) from exc
    finally:
        if store is not None:
            counts = engine.counts.as_dict() if engine else {}
            prog = getattr(engine, "last_progress", None) if engine else None
            info = {**counts, "wall_s": time.monotonic() - t0,
                    "rig_time_s": prog.rig_time_s if prog else None,
                    "positions_done": prog.positions_done if prog else None}
            if error is not None:
                info["error"] = error
            store.finish(status, info)
            store.event("session_end", status=status, **info)
        glink.close()
        dlink.close()
    return SweepResult(out, status, engine.counts, getattr(engine, "last_progress", None))


def run_emulated(plan: Plan | None, out_dir: str | Path, *, world: str | Path | None = None,
                 seed: int | None = None, speedup: float | None = None,
                 faults: dict[str, Any] | None = None, **kwargs: Any) -> SweepResult:
    """run_sweep on an embedded emulator (firmware_sim.start_emulator, real ptys)."""
    try:
        import firmware_sim
        start_emulator = firmware_sim.start_emulator
    except (ImportError, AttributeError):
        raise InputError("the emulator (firmware_sim.start_emulator) is not available") from None
    world = str(Path(world).resolve()) if world else None   # a resume may start elsewhere
    extra = {"emulator": {"world": world, "seed": seed, "speedup": speedup, "faults": faults}}
    try:
        emu = start_emulator(world=world, seed=seed, speedup=speedup, faults=faults)
    except firmware_sim.EmulatorError as exc:
        if exc.returncode == 2:   # it refused its input (a bad world file or --fault)
            reason = exc.reason.removeprefix("python -m firmware_sim: error: ")
            raise InputError(f"{world}: {reason}" if world and reason.startswith("[")
                             else reason or str(exc)) from None
        raise EngineError(str(exc).splitlines()[0]) from None
    with emu:
        return run_sweep(plan, emu.gantry_port, emu.droplet_port, out_dir, seed=seed,
                         extra=extra, **kwargs)
