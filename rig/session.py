"""A sweep session: ports in, run directory out (handshake, lock, resume checks, clean stop).

``run_sweep`` opens the two ports, shakes hands with both devices, creates or
reopens the run directory (one writer at a time: the store's lock), checks a
resume against what ``start.json`` recorded, runs the engine, and always ends
with ``stop.json`` (status, counts, the error text and the command that resumes
the run). ``run_emulated`` does the same on an embedded emulator. The first
Ctrl-C finishes the current point and stops cleanly; the second aborts.
"""

from __future__ import annotations

import contextlib
import math
import platform
import shlex
import errno
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Callable, Iterator

from analysis.errors import InputError
from analysis.files import REFUSED_WRITE_ERRNOS, refused_write as as_refused
from rig.config import PLANNING_SETTINGS, RigConfig, config_from_snapshot
from rig.droplet import CommandRefused
from rig.result_line import ParseError
from rig.engine import Engine
from rig.gantry import GrblAlarm, GrblError, GrblProtocolError
from rig.kinematics import Kinematics, MachinePos
from rig.link import Link, LinkLost, LinkTimeout, PortGone
from rig.plans import Plan, check_travel, plan_from_params
from rig.recovery import EngineError, PortLost
from rig.runstore import RunStore, read_columns
from rig.serial_devices import SerialDroplet, SerialGantry
from rig.tally import Tally
from rig.status import RunStatus

__all__ = ["SweepResult", "run_sweep", "run_emulated", "versions", "resume_differences",
           "check_rows_against_plan", "START_TRIES"]

START_TRIES = 6   # handshakes (reset, $$, get_id, rnb_ck) before the rig is declared mute (a port
#   that vanishes on 8 % of lines, as the faults test does, fails a handshake half the time)
SETTINGS_READS = 16  # `$$` reads at most, until every setting has two agreeing answers
SETTINGS_MIN_READS = 3

#: The faults the handshake retries (a garbled or lost reply); anything else is a crash.
_HANDSHAKE_FAULTS = (LinkLost, LinkTimeout, GrblError, GrblAlarm, GrblProtocolError, ParseError,
                     CommandRefused)


@dataclass
class SweepResult:
    """What run_sweep did: the run directory, how it ended, and the session's tally."""

    run_dir: Path
    status: RunStatus
    tally: Tally


class KeptGantry:
    """A gantry port kept open across the runs of one process (``run_sweep(..., keep=...)``,
    the fleet's phases). Opening a GRBL port resets its Arduino (the DTR pulse: position lost,
    Alarm), so the first run opens it and the later ones reuse the link; a run then starts
    where the last one left the machine without homing, if the controller agrees (Idle at that
    position: ``Engine.start_at``). ``position`` is None when unknown: no run yet, a run that
    ended in an error, or a link reopened since. ``close()`` when done."""

    def __init__(self) -> None:
        self.link: Link | None = None
        self.position: MachinePos | None = None
        self._reconnects = 0

    def _take(self, port: str, opener: Callable[[str], Any] | None) -> Link:
        if self.link is not None and self.link.spec != port:
            self.close()
        if self.link is None:
            self.link = Link(port, opener=opener, name="gantry")
            self.position = None
        elif self.link.reconnects != self._reconnects:   # reopened: the controller reset
            self.position = None
        return self.link

    def _ended(self, position: MachinePos | None) -> None:
        """A run ended: where it left the machine (None: unknown, the link is closed)."""
        if position is None:
            self.close()
            return
        self.position = position
        self._reconnects = self.link.reconnects if self.link is not None else 0

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        self.link, self.position = None, None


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


def refused_write(exc: OSError, out: Path) -> str:
    """One line for a write the system refused inside the run ``out``: where, what, and
    that the run resumes once that is fixed."""
    exc = as_refused(exc, out)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        todo = "free some space"
    elif exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        todo = "make it writable"
    else:
        todo = "fix that"
    return f"{exc.filename}: the system refused a write ({exc.strerror}); {todo}, then resume"


# -- resume checks -------------------------------------------------------------------
def _faults_key(faults: Any) -> dict[str, float] | Any:
    """Faults as {device.key: value} whatever form they were given in (dict, ["k=v", ...])."""
    if faults is None:
        return {}
    items = faults.items() if isinstance(faults, dict) else (
        str(f).partition("=")[::2] for f in ([faults] if isinstance(faults, str) else faults))
    out: dict[str, float] = {}
    for k, v in items:
        try:
            out[str(k).strip()] = float(v)
        except (TypeError, ValueError):
            return faults    # not comparable as numbers: compare as given
    return out


def resume_differences(start: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """What a resume was given that differs from what ``start.json`` recorded.

    `given` may hold ``plan`` (a Plan), ``world``, ``seed``, ``faults`` (emulated runs) and
    ``gantry_port``, ``droplet_port`` (real ports); a key that is absent or None was not
    given and is taken from start.json."""
    diffs: list[str] = []
    rec_plan = start.get("plan") or {}
    plan = given.get("plan")
    if plan is not None:
        if plan.name != rec_plan.get("name"):
            diffs.append(f"plan {plan.name!r} (recorded {rec_plan.get('name')!r})")
        elif plan.params != rec_plan.get("params"):
            diffs.append(f"plan parameters {plan.params} (recorded {rec_plan.get('params')})")
    emu = start.get("emulator") or {}
    if given.get("world") is not None and given["world"] != emu.get("world"):
        diffs.append(f"--world {given['world']} (recorded {emu.get('world')})")
    if given.get("seed") is not None and given["seed"] != (emu.get("seed") if emu
                                                          else start.get("seed")):
        diffs.append(f"--seed {given['seed']} (recorded {emu.get('seed', start.get('seed'))})")
    if given.get("faults") is not None and \
            _faults_key(given["faults"]) != _faults_key(emu.get("faults")):
        diffs.append(f"--fault {given['faults']} (recorded {emu.get('faults')})")
    devices = start.get("devices") or {}
    for dev in ("gantry", "droplet") if not emu else ():   # an emulator's ptys are new each time
        port = given.get(f"{dev}_port")
        rec = (devices.get(dev) or {}).get("port")
        if port is not None and rec is not None and port != rec:
            diffs.append(f"--{dev} {port} (recorded {rec})")
    return diffs


def check_rows_against_plan(run_dir: str | Path, plan: Plan) -> list[str]:
    """Rows on disk that are not the plan's: a point or repeat it does not have, or a
    requested pose or power that differs from the plan's point (at most 3 named)."""
    cols = read_columns(run_dir, ["point", "repeat", "req_range_cm", "req_theta_deg",
                                  "req_phi_deg", "power"])
    if not len(cols["point"]):
        return []
    points = {pt.index: pt for pt in plan.points()}
    seen: dict[int, tuple] = {}
    bad: list[str] = []
    for i, r, rng, th, ph, pw in zip(*(cols[k] for k in ("point", "repeat", "req_range_cm",
                                                          "req_theta_deg", "req_phi_deg",
                                                          "power"))):
        key = (i, r >= (points[i].repeats if i in points else 0), rng, th, ph, pw)
        if i in seen and seen[i] == key:
            continue
        seen[i] = key
        pt = points.get(i)
        if pt is None:
            bad.append(f"point {i} is not in plan {plan.name!r}")
        elif r >= pt.repeats:
            bad.append(f"point {i} repeat {r} is beyond the plan's {pt.repeats} repeats")
        elif not (_close(rng, pt.pose.range_cm) and _close(th, math.degrees(pt.pose.theta))
                  and _close(ph, math.degrees(pt.pose.phi)) and pw == pt.power):
            bad.append(f"point {i} was measured at ({rng:g} cm, {th:g} deg, {ph:g} deg, "
                       f"power {pw}), the plan asks ({pt.pose.range_cm:g} cm, "
                       f"{math.degrees(pt.pose.theta):g} deg, {math.degrees(pt.pose.phi):g} deg, "
                       f"power {pt.power})")
        if len(bad) >= 3:
            break
    return bad


def _close(a: float | None, b: float) -> bool:
    return a is not None and abs(float(a) - b) <= 1e-6 * max(1.0, abs(b))


def _resume_refusal(out: Path, what: list[str]) -> InputError:
    return InputError(f"{out}: the resume differs from the run: {'; '.join(what)} "
                      "(use --force-resume to resume anyway; it is recorded)")


def _default_resume_hint(out: Path, gantry_port: str, droplet_port: str,
                         emulated: bool) -> str:
    cmd = ["droplet-rig", "sweep", "--resume", str(out)]
    cmd += ["--emulate"] if emulated else ["--gantry", gantry_port, "--droplet", droplet_port]
    return shlex.join(cmd)


# -- the session ---------------------------------------------------------------------
def agreed_settings(read: Callable[[], dict[int, float]], *, needed=tuple(PLANNING_SETTINGS),
                    max_reads: int = SETTINGS_READS,
                    min_reads: int = SETTINGS_MIN_READS) -> dict[int, float]:
    """The controller's settings from repeated ``$$`` reads (``read``), setting by setting: a
    value is kept when two reads give it. On a noisy line a whole read is rarely clean (a
    garbled line is missing from it, or a flipped digit gives another value), but each line
    is clean in most reads. Reads stop when every setting the host needs (``needed``) and
    every setting seen in two reads has a value given by two reads and by more than any other, and the last read
    agreed nothing new (at least ``min_reads``). A read that fails (a lost ``ok``) counts as
    a read. GrblProtocolError, saying what was seen, when ``max_reads`` do not settle it."""
    seen: dict[int, dict[float, int]] = {}
    reads = failed = 0
    agreed: dict[int, float] = {}
    last_error = None
    while reads < max_reads:
        reads += 1
        try:
            one = read()
        except (GrblError, GrblProtocolError, LinkTimeout) as exc:
            failed += 1
            last_error = exc
            continue
        for k, v in one.items():
            seen.setdefault(k, {})
            seen[k][v] = seen[k].get(v, 0) + 1
        before = agreed
        agreed = {k: v for k, v in ((k, _leader(vals)) for k, vals in seen.items())
                  if v is not None}
        present = {k for k, vals in seen.items() if sum(vals.values()) >= 2}
        settled = (present <= set(agreed) and set(needed) <= set(agreed)
                   and agreed == before and reads - failed >= min_reads)
        if settled:
            return dict(sorted(agreed.items()))
    missing = sorted((set(needed) | {k for k, vals in seen.items() if sum(vals.values()) >= 2})
                     - set(agreed))
    what = (f"no two agreeing values for {', '.join(f'${k}' for k in missing[:4])}"
            if missing else "the answers kept changing")
    fails = f"; {failed} reads failed ({last_error})" if failed else ""
    raise GrblProtocolError(f"gantry: '$$' read {reads} times: {what} (line noise: values "
                            f"seen {sum(len(v) for v in seen.values())} for {len(seen)} "
                            f"settings){fails}")


def _leader(counts: dict[float, int]) -> float | None:
    """The value given by at least two reads and by more reads than any other, else None."""
    ranked = sorted(counts.items(), key=lambda vc: -vc[1])
    if ranked[0][1] < 2 or (len(ranked) > 1 and ranked[1][1] == ranked[0][1]):
        return None
    return ranked[0][0]


def _handshake(gantry: SerialGantry, droplet: SerialDroplet, glink: Link, dlink: Link,
               config: RigConfig) -> tuple[dict, dict, RigConfig]:
    """Reset the gantry, read `$$` (until two reads agree), identify the Droplet; each asked
    again after a garbled reply or a lost port, START_TRIES times."""
    tries = 0
    while True:
        try:
            gid = gantry.start()
            settings = agreed_settings(gantry.settings)
            gantry.use_settings(settings)
            config = config.with_settings(settings)
            did = droplet.start()
            return gid, did, config
        except PortGone as exc:
            raise PortLost(str(exc)) from exc
        except _HANDSHAKE_FAULTS as exc:
            tries += 1
            if tries >= START_TRIES:
                raise EngineError(f"the rig did not answer as expected: {exc}") from exc
            if isinstance(exc, LinkLost):
                for link in (glink, dlink):
                    try:
                        link.reconnect(config.timeouts.reconnect_s)
                    except PortGone as gone:
                        raise PortLost(str(gone)) from gone


def _robot_ids(extra: dict[str, Any] | None, did: dict[str, Any]) -> dict[str, Any]:
    """start.json's ``rx_robot`` and ``tx_robot``: the caller's (``extra``: the user's
    --rx-robot/--tx-robot, the emulator's mount), else RX's from the extended console's
    ``get_id``; None when unknown (264557f has no get_id and prints ``ID-> 0``)."""
    extra = extra or {}
    rx = extra.get("rx_robot")
    if rx is None and did.get("id"):
        try:
            rx = int(str(did["id"]), 16)
        except ValueError:
            rx = None
    return {"rx_robot": rx, "tx_robot": extra.get("tx_robot")}


def run_sweep(plan: Plan | None, gantry_port: str, droplet_port: str, out_dir: str | Path, *,
              config: RigConfig | None = None, seed: int | None = None,
              progress: Callable[[Tally], None] | None = None,
              on_row: Callable[[dict[str, Any]], None] | None = None,
              resume: bool = False, force_resume: bool = False,
              md: dict[str, Any] | None = None, extra: dict[str, Any] | None = None,
              handle_sigint: bool = True, opener: Callable[[str], Any] | None = None,
              resume_hint: str | None = None, emulator: dict[str, Any] | None = None,
              store: RunStore | None = None,
              rig_clock: Callable[[], float | None] | None = None,
              stop: threading.Event | None = None,
              rig_time_limit_s: float | None = None,
              keep: KeptGantry | None = None) -> SweepResult:
    """Run `plan` on the rig behind two serial ports into the run directory `out_dir`.

    `rig_time_limit_s`: rig seconds this session may spend (``Engine.rig_time_limit_s``): it
    stops before a point that would cross them, status interrupted, stop.json ``stopped``
    "budget".
    `rig_clock()`: virtual seconds of an emulated rig (``EmulatorHandle.clock``); without
    it rig time is the Droplet's ``sim_clock`` when it has one, else the wall clock.
    `md`: the user's metadata (JSON values), stored as start.json ``md`` and in every part.
    `on_row(row)`: called with each row as it is stored. `progress(tally)`: after each point.
    With `resume`, `out_dir` is an existing run: its plan and configuration come from
    start.json (`plan` may be None); the (point, repeat) pairs on disk are skipped. A resume
    whose plan, ports (or, through run_emulated, world, seed, faults) differ from what
    start.json recorded, or whose rows on disk are not the recorded plan's, is refused
    (InputError) unless `force_resume`; what each resume was given is appended to start.json
    ``resumes``. A run directory has one writer at a time (RunLocked, an InputError, for the
    second). A new `out_dir` must not exist. Bad input raises InputError before anything is
    written; a run that cannot go on raises EngineError after writing stop.json (status
    ``error`` or ``port_lost``, the error text, and ``resume`` with the command that continues
    it). `extra`: more top-level start.json keys (kept for older callers; prefer `md`).
    `emulator`: what run_emulated records (world, seed, speedup, faults). `store`: the run,
    already opened (locked) by the caller, for a resume; run_sweep closes it. `stop`: an
    event the caller sets to stop after the current point (the command line's SIGINT and
    SIGTERM, ``lab.stopping``; its ``reason`` attribute, when it has one, is stop.json
    ``stopped``); give ``handle_sigint=False`` with it. `keep`: the gantry port kept open from
    the last run of this process (``KeptGantry``): the run does not home when the machine is
    where that run left it.
    """
    out = Path(out_dir)
    if resume:
        if store is None:
            store = RunStore.open(out)  # the lock first: a second writer is refused here
        try:
            start = store.start
            try:
                stored = plan_from_params(start["plan"]["name"], start["plan"]["params"])
            except (KeyError, TypeError):
                raise InputError(f"{out}/start.json: no plan recorded") from None
            given = {"plan": plan, "gantry_port": None if emulator else gantry_port,
                     "droplet_port": None if emulator else droplet_port, **(emulator or {})}
            diffs = resume_differences(start, given)
            diffs += check_rows_against_plan(out, stored)
            if diffs and not force_resume:
                raise _resume_refusal(out, diffs)
            plan = stored
            if config is None:
                config = config_from_snapshot(start.get("config", {}))
        except BaseException:
            store.close()
            raise
    else:
        diffs = []
        if plan is None:
            raise InputError("no plan given")
        if out.exists():
            raise InputError(f"{out}: already exists (use --resume {out} to continue a run)")
        if not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such directory")
    config = config or RigConfig()
    emulated = emulator is not None or bool((extra or {}).get("emulator")) or bool(
        store is not None and store.start.get("emulator"))
    hint = resume_hint or _default_resume_hint(out, gantry_port, droplet_port, emulated)

    try:
        glink = (Link(gantry_port, opener=opener, name="gantry") if keep is None
                 else keep._take(gantry_port, opener))
        start_at = keep.position if keep is not None else None
        try:
            dlink = Link(droplet_port, opener=opener, name="droplet")
        except BaseException:
            if keep is not None:
                keep._ended(None)
            glink.close()
            raise
    except BaseException:
        if store is not None:
            store.close()
        raise
    engine: Engine | None = None
    status = "error"
    error: str | None = None
    started = False      # stop.json is written once the session has begun, or on an error
    unsaved: OSError | None = None     # the last rows, refused by the system at the end
    between_points = False
    t0 = time.monotonic()
    try:
        gantry = SerialGantry(glink, config)
        droplet = SerialDroplet(dlink, config)
        gid, did, config = _handshake(gantry, droplet, glink, dlink, config)
        devices = {"gantry": {"port": gantry_port, **gid}, "droplet": {"port": droplet_port, **did}}
        kin = Kinematics(config.mount, config.gantry.settings,
                         origin_at_home=gantry.client.origin_at_home)
        check = check_travel(plan, kin)
        if store is not None:
            given = {k: v for k, v in (emulator or {}).items() if k != "speedup"}
            store.record_resume({
                "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "given": {
                    **given, "ports": {"gantry": gantry_port, "droplet": droplet_port},
                    "config": config.snapshot() if config is not None else None},
                "devices": devices, "differences": diffs, "forced": bool(diffs),
                "done": len(store.done_pairs()), "versions": versions()})
            store.event("resume", devices=devices, done=len(store.done_pairs()),
                        differences=diffs)
            store.event("session_start", resume=True)
            started = True
        else:
            robots = _robot_ids(extra, did)
            start = {
                "format": 1, "uid": uuid.uuid4().hex,
                "plan": {"name": plan.name, "params": plan.params},
                "positions": check.positions, "measurements": check.measurements,
                "config": config.snapshot(), "seed": seed, "versions": versions(),
                "devices": devices, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "md": dict(md or {}), "resumes": [],
                **({"emulator": emulator} if emulator is not None else {}),
                **(extra or {}), **robots,
            }
            store = RunStore.create(out, start)
            store.event("session_start", resume=False)
            started = True
        if stop is not None:          # looked at after every point, where the engine stops
            user_progress = progress

            def progress(tally: Tally) -> None:
                if user_progress is not None:   # first: it may set the event itself
                    user_progress(tally)
                if stop.is_set():
                    engine.stopped_by = engine.stopped_by or getattr(stop, "reason", None)
                    engine.request_stop()
        engine = Engine(gantry=gantry, droplet=droplet, store=store, config=config, kin=kin,
                        progress=progress, on_row=on_row, rig_clock=rig_clock,
                        rig_time_limit_s=rig_time_limit_s, start_at=start_at)
        if stop is not None and stop.is_set():
            engine.request_stop()
        with _stop_on_sigint(engine, handle_sigint):
            engine.run(plan)
        between_points = True        # the engine returned: no move was cut short
        status = RunStatus.INTERRUPTED if engine.stop_requested else RunStatus.COMPLETE
    except KeyboardInterrupt:
        status = RunStatus.INTERRUPTED
        raise
    except PortLost as exc:
        status, error = RunStatus.PORT_LOST, str(exc)
        raise
    except InputError:
        raise
    except EngineError as exc:
        error = str(exc)
        raise
    except OSError as exc:     # the system refused a write (disk full, read-only): resumable
        if as_refused(exc, out).errno in REFUSED_WRITE_ERRNOS:
            error = refused_write(exc, out)
        else:                  # any other OSError: a crash, as below
            error = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise EngineError(error) from exc
    except Exception as exc:   # a crash: recorded with its text, the run resumable
        error = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise EngineError(error) from exc
    finally:
        try:
            if store is not None and (started or error is not None):
                tally = engine.tally if engine else Tally()
                info: dict[str, Any] = {**tally.as_dict(), "wall_s": time.monotonic() - t0,
                                        "rig_time_s": tally.rig_time_s if engine else None,
                                        "positions_done": tally.positions_done if engine else None}
                if error is not None:
                    info["error"] = error
                if engine is not None and engine.stopped_by:
                    info["stopped"] = engine.stopped_by
                if status != RunStatus.COMPLETE:
                    info["resume"] = hint
                try:
                    store.finish(status, info)
                except OSError as exc:     # the rows refused (stop.json says so, if it fit)
                    unsaved = exc
                finally:       # even when the rows could not be written: the session ended
                    try:
                        store.event("session_end", status=status, **info)
                    except OSError:
                        pass   # the disk refuses this too: stop.json (if it fit) says it
        finally:
            if store is not None:
                store.close()
            if keep is None:
                glink.close()
            else:      # the position is known after a run that ended between points
                keep._ended(engine.position if between_points and engine is not None else None)
            dlink.close()
    if unsaved is not None:   # only here when nothing else is being raised
        raise EngineError(refused_write(unsaved, out)) from unsaved
    return SweepResult(out, status, engine.tally)

