"""The rig: one world, one virtual clock, the gantry and the Droplet pair.

`Rig` drives both device state machines forward in time consistently and owns
each device's serial fault injection, so both transports (ptys and ``sim://``)
behave alike. Transports only move bytes: ``feed(device, data)`` and
``read(device)``, and ask the rig how far to let time run:

- virtual mode (default): ``step()`` jumps to the next event whenever the host
  is waiting, so the rig runs as fast as the host asks;
- paced mode (``speedup=X``; ``realtime`` = 1): ``sync()`` runs the clock to
  X times the wall seconds elapsed, ``wall_wait()`` says how long to sleep.

The Droplet's truth pose comes from the gantry's *actual* axes through the
world's ``[gantry]`` mount (docs/architecture.md, "Gantry kinematics").
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np

from .clock import Pacer, VirtualClock
from .consoles import make_droplet
from .faults import DEVICES, SerialFaults, parse_fault_overrides
from .grbl import Build, Gantry
from .world import World, load_world

_TWO_PI = 2.0 * math.pi
IDLE_QUANTUM_S = 0.010   # virtual mode: idle wall time is credited in these steps
#: virtual mode: a shorter idle before a command the 5-tick rule would turn away is the host's
#: own processing and credits nothing; a longer one credits the nearest whole number of quanta,
#: so a host's deliberate pause of a round length (20 ms) lies mid-way between two credits, not
#: on the edge where the scheduler's jitter would give one run a quantum more than the next
IDLE_MIN_S = 0.015


def wrap_angle(a: float) -> float:
    """Wrap radians to (-pi, pi]."""
    return math.pi - ((math.pi - a) % _TWO_PI)


def mount_pose(mount, x_mm: float, y_deg: float, z_deg: float) -> tuple[float, float, float]:
    """Gantry axes -> (R_cm, theta_rad, phi_rad) through a [gantry] mount."""
    a_rx = math.radians(y_deg - mount.rx_zero_deg)
    a_tx = math.radians(z_deg - mount.tx_zero_deg)
    return (mount.r_at_home_cm + x_mm / 10.0, wrap_angle(-a_rx), wrap_angle(a_tx - a_rx))


def resolve_world(world=None, faults=None) -> World:
    """A World from a World, a path or None (the shipped default), with
    ``faults`` overrides (``["gantry.limit_hit=0.1"]`` or a mapping) applied."""
    if not isinstance(world, World):
        world = load_world(None if world is None else Path(world))
    overrides = parse_fault_overrides(faults)
    return world.with_overrides(overrides) if overrides else world


#: The gantry's position in a measurement's key: in 1e-4 mm or deg (below a step), offset to
#: be non-negative (SeedSequence takes unsigned words).
KEY_UNITS = 1e4
KEY_OFFSET = 1 << 40


class Rig:
    """World + clock + gantry + Droplet pair (+ serial faults per device).

    world: World, TOML path or None (default world); seed: int or None (the
    world's ``seed``; if that is unset too, fresh entropy, kept in
    ``self.seed``); speedup: None (or inf) = virtual time, X = X times real time;
    realtime: speedup 1; faults: fault overrides as for ``--fault``; mount: (RX id, TX id)
    of the world's ``[[robot]]`` tables (default the first two; `mount` swaps them later).
    All methods are safe to call from several threads (``self.lock``).
    """

    def __init__(self, world=None, seed: int | None = None, *, speedup: float | None = None,
                 realtime: bool = False, faults=None, mount: tuple[int, int] | None = None):
        self.world = resolve_world(world, faults)
        if mount is not None:
            self.world = self.world.mounted(*mount)
        if seed is None:
            seed = self.world.seed
        ss = np.random.SeedSequence(seed)
        self.seed = int(ss.entropy) if seed is None else int(seed)
        rg, rd, fg, fd = (np.random.default_rng(s) for s in ss.spawn(4))
        if realtime and speedup is None:
            speedup = 1.0
        if speedup is not None and math.isinf(speedup):
            speedup = None             # infinitely fast is virtual time: as fast as the host asks
        self.pacer = Pacer(speedup) if speedup is not None else None
        self.lock = threading.RLock()
        self.clock = VirtualClock()
        gf = self.world.faults.gantry
        build = Build(homing_force_set_origin=self.world.gantry.grbl_build == "force_set_origin")
        self.gantry = Gantry(rg, settings=self.world.gantry.settings_map, build=build,
                             encoder_resolution_mm=self.world.gantry.encoder_resolution_mm,
                             missed_steps=gf.missed_steps, missed_steps_mm=gf.missed_steps_mm,
                             limit_hit=gf.limit_hit)
        self.droplet = make_droplet(self.world, rd, self.pose)
        self._key_entropy = np.random.SeedSequence(self.seed).generate_state(2).tolist()
        self._key_at: tuple[int, ...] | None = None
        self._key_seq = 0
        self.droplet.keyer = self.measurement_key
        self._gap_clock = self.pacer is None and self.droplet.gap_sensitive
        self.faults = {"gantry": SerialFaults(gf, fg, self._gantry_context),
                       "droplet": SerialFaults(self.world.faults.droplet, fd,
                                               self._droplet_context)}
        self._devices = {"gantry": self.gantry, "droplet": self.droplet}
        self._connected = {d: True for d in DEVICES}
        self._active_wall: float | None = None   # virtual mode: wall time of the last activity
        #: test-only: device -> binary file receiving what the device sent, before faults
        self.tap: dict = {}
        for name, dev in self._devices.items():
            self._emit(name, dev.advance(0.0))

    @property
    def virtual(self) -> bool:
        """True in pure virtual time (no pacing)."""
        return self.pacer is None

    @property
    def now(self) -> float:
        """Virtual seconds since the rig was built."""
        return self.clock.now

    @property
    def mounted(self) -> tuple[int, int]:
        """(RX id, TX id) of the robots on the rig."""
        return self.world.rx_id, self.world.tx_id

    def mount(self, rx: int, tx: int) -> tuple[int, int]:
        """Swap robots, as an operator does on a real rig: robot ``rx`` becomes RX and
        ``tx`` TX (ids of the world's ``[[robot]]`` tables; WorldError, and no change, for
        an unknown one). The gantry and the clock are untouched; the next measurement
        sees the new pair."""
        with self.lock:
            world = self.world.mounted(rx, tx)
            self.droplet.remount(world)
            self.world = world
            return self.mounted

    def pose(self) -> tuple[float, float, float]:
        """The true (R_cm, theta_rad, phi_rad) from the gantry's actual axes."""
        return mount_pose(self.world.gantry, *self.gantry.actual_position())

    def _at(self) -> tuple[int, ...]:
        """The gantry's actual position in KEY_UNITS."""
        return tuple(int(round(v * KEY_UNITS)) for v in self.gantry.actual_position())

    def _gantry_context(self) -> tuple[int, ...]:
        """The context of the gantry line's faults: the gantry's position. The lines a host
        exchanges with the gantry standing at a point are numbered from the first one there,
        so a resumed run that comes back to the point meets the uninterrupted run's faults."""
        return tuple(v + KEY_OFFSET for v in self._at())

    def _droplet_context(self) -> tuple[int, ...]:
        """The context of the Droplet line's faults: the measurement request the line goes
        with, as `measurement_key` numbers it (the pair, the position, the number of requests
        made there so far), so a request at a point meets the faults the same request met
        in the uninterrupted run."""
        at = self._at()
        seq = self._key_seq if at == self._key_at else 0
        return (*self.mounted, *(v + KEY_OFFSET for v in at), seq)

    def measurement_key(self) -> list[int]:
        """The key of one measurement request's randomness: (the seed, the pair mounted, the
        gantry's position, the request's number since the gantry came to that position). A
        host that resumes a run re-homes and returns to the point it measures next, so the
        same request at the same point draws the same numbers as in the uninterrupted run;
        a counter of requests since the rig started would not survive the restart."""
        at = self._at()
        if at != self._key_at:
            self._key_at, self._key_seq = at, 0
        seq = self._key_seq
        self._key_seq += 1
        return [*self._key_entropy, *self.mounted, *(v + KEY_OFFSET for v in at), seq]

    # -- bytes
    def feed(self, device: str, data: bytes) -> bool:
        """Host bytes for ``device``; True if the port vanishes now (the
        transport must then close it and call ``disconnect``)."""
        with self.lock:
            if not self._connected[device]:
                return False
            if self._gap_clock and device == "droplet":
                self._credit_idle()
            # line by line: each line meets the faults of the context it arrives in, after
            # the line before it reached the device, however the transport cut the stream
            data = bytes(data)
            vanish = False
            start = 0
            while start < len(data) and not vanish:
                end = data.find(b"\n", start)
                end = len(data) if end < 0 else end + 1
                got, vanish = self.faults[device].inbound(data[start:end])
                if got:
                    self._emit(device, self._devices[device].feed(got))
                start = end
            self._note_active()
            return vanish

    def _credit_idle(self) -> None:
        """Virtual mode: the wall seconds a host paused before a Droplet command pass in virtual
        time too, when they decide what the console does with it.

        While something is pending, virtual time jumps ahead of the wall clock; while
        nothing is, it would stand still, and a host that paces its commands (the 2013
        console ignores one within 5 RTC ticks of the last) could not be seen pausing. So,
        with a console whose behaviour depends on those gaps (``gap_sensitive``), a command
        that would now be turned away (``gap_open``: an instant reply came just before) is
        preceded by the wall time the rig sat idle since its last activity (a feed or an
        event), as the nearest whole number of IDLE_QUANTUM_S steps; a pause under
        IDLE_MIN_S is the host's own processing and credits nothing. Any other pause (a fit
        between sweeps, a slow write to disk, a drain for quiet) leaves virtual time alone:
        it changes nothing the rig does, and runs stay reproducible.
        """
        if self._active_wall is not None and self.next_event() is None \
                and self.droplet.gap_open():
            idle = time.monotonic() - self._active_wall
            if idle >= IDLE_MIN_S:
                self.advance(round(idle / IDLE_QUANTUM_S) * IDLE_QUANTUM_S)

    def _note_active(self) -> None:
        if self._gap_clock:
            self._active_wall = time.monotonic()

    def read(self, device: str) -> bytes:
        """The bytes ``device`` has put on the wire so far (drains them)."""
        with self.lock:
            return self.faults[device].release(self.clock.now)

    def has_output(self, device: str) -> bool:
        with self.lock:
            return self.faults[device].has_ready(self.clock.now)

    def disconnect(self, device: str) -> None:
        """The port went away: in-flight bytes are lost, output is discarded."""
        with self.lock:
            self._connected[device] = False
            self.faults[device].clear()

    def reconnect(self, device: str) -> None:
        """The port is back. The gantry's Arduino resets (banner, Alarm, step
        counters lost); the Droplet keeps its state."""
        with self.lock:
            self._connected[device] = True
            self.faults[device].clear()
            if device == "gantry":
                self._emit(device, self.gantry.power_cycle())

    def opened(self, device: str) -> bool:
        """A host has just opened the port: stale output is dropped; the gantry's
        Arduino resets (the DTR pulse of every open: step counters lost, Alarm) and
        prints its banner. The Droplet, on its own battery, keeps its state.
        Returns True when the device reset."""
        with self.lock:
            self.faults[device].clear()
            if device == "gantry":
                self._emit(device, self.gantry.power_cycle())
                return True
            return False

    def connected(self, device: str) -> bool:
        return self._connected[device]

    def _emit(self, device: str, out: bytes) -> None:
        if out and self._connected[device]:
            tap = self.tap.get(device)
            if tap is not None:
                tap.write(out)
            self.faults[device].outbound(out, self.clock.now)

    # -- time
    def next_event(self) -> float | None:
        """Virtual seconds until any device (or held-back output) is due."""
        with self.lock:
            best = None
            now = self.clock.now
            for name, dev in self._devices.items():
                for t in (dev.next_event(), self.faults[name].next_release(now)):
                    if t is not None and (best is None or t < best):
                        best = t
            return best

    def advance(self, dt: float) -> None:
        """Run both devices ``dt`` virtual seconds, stopping at every event."""
        if not math.isfinite(dt):
            raise ValueError(f"dt must be finite, got {dt}")
        with self.lock:
            left = max(float(dt), 0.0)
            idle_steps = 0
            while True:
                ne = self.next_event()
                step = left if ne is None or ne > left else ne
                self.clock.advance(step)
                for name, dev in self._devices.items():   # gantry first: pose() is current
                    self._emit(name, dev.advance(step))
                left -= step
                idle_steps = idle_steps + 1 if step <= 1e-12 else 0
                if left <= 1e-12 and (ne is None or ne > 1e-12 or idle_steps > 100):
                    return

    def step(self) -> bool:
        """Virtual mode: jump to the next event. False if nothing is pending."""
        with self.lock:
            ne = self.next_event()
            if ne is None:
                return False
            self.advance(ne)
            self._note_active()
            return True

    def sync(self) -> None:
        """Paced mode: run the clock up to the pacer's target."""
        if self.pacer is None:
            return
        with self.lock:
            target = self.pacer.target(self.clock.now)
            if target > self.clock.now:
                self.advance(target - self.clock.now)

    def wall_wait(self) -> float | None:
        """Paced mode: wall seconds until the next event (None: nothing pending)."""
        ne = self.next_event()
        if ne is None:
            return None
        if self.pacer is None:
            return 0.0
        return self.pacer.wall_seconds(ne)
