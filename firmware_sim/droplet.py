"""The Droplet pair: RX on the serial console, TX answering its IR requests.

A pure state machine (docs/architecture.md, "Emulator"): `feed(bytes)` takes
console input and returns what the device sends at once (the echo, instant
replies); `advance(dt)` lets `dt` virtual seconds pass and returns what was
sent meanwhile; `next_event()` says how long until the device next has
something to do. No I/O, no wall clock, no threads; all randomness comes from
the `numpy.random.Generator` it is given.

The world's ``[droplet] firmware`` picks the console: ``"264557f"`` is
cu-droplet commit 264557f exactly (firmware_sim.console2013); ``"extended"``
is that build's measurement plus this project's documented extensions (here).
`consoles.make_droplet(world, rng, pose)` builds the right one. A command's work is a
generator job yielding virtual-second delays, run by the gantry's runner class
(`firmware_sim.jobs.JobRunner`), which takes the next job from `_next_job`
when one ends.

docs/protocol.md ("Droplet console") is the byte-for-byte reference.
"""

from __future__ import annotations

import zlib
from collections import deque
from dataclasses import dataclass
from typing import Callable, Generator

import numpy as np

from . import physics, rnb2013, sensing
from . import timing2013 as T
from .jobs import EPS_S, Job, JobRunner, done
from .world import UntabulatedPowerError, World

__all__ = [
    "DropletPair", "ExtendedDroplet", "Measurement", "PoseFn",
    "BUFFER_SIZE", "MAX_PENDING_LINES", "MAX_TRIES", "RNB_N_MAX",
    "POST_BROADCAST_DELAY_S", "TIME_FOR_SET_IR_POWERS_S", "TIME_FOR_GET_IR_VALS_S",
    "DELAY_BETWEEN_RB_MEASUREMENTS_S", "DELAY_BETWEEN_RB_TRANSMISSIONS_S", "RETRY_DELAY_S",
    "baseline_time_s", "try_time_s", "matrix_time_s", "failure_time_s",
]

PoseFn = Callable[[], tuple[float, float, float]]

# 2013 firmware timing (``timing2013``: the firmware's delays in ms), in seconds; the extended
# console times a firmware ms as 1 ms (the 264557f console as one RTC tick, 1/1024 s)
POST_BROADCAST_DELAY_S = T.POST_BROADCAST_DELAY / 1000.0              # after the IR request
TIME_FOR_SET_IR_POWERS_S = T.TIME_FOR_SET_IR_POWERS / 1000.0          # TX sets its digipots
TIME_FOR_GET_IR_VALS_S = T.TIME_FOR_GET_IR_VALS / 1000.0              # one reading of all sensors
DELAY_BETWEEN_RB_MEASUREMENTS_S = T.DELAY_BETWEEN_RB_MEASUREMENTS / 1000.0    # after each reading
DELAY_BETWEEN_RB_TRANSMISSIONS_S = T.DELAY_BETWEEN_RB_TRANSMISSIONS / 1000.0  # after each emitter
RETRY_DELAY_S = T.RETRY_DELAY_TICKS / 1000.0                          # before each retry
MAX_TRIES = T.MAX_TRIES

BUFFER_SIZE = 32          # console input buffer; 31 characters plus the terminating NUL
MAX_PENDING_LINES = 16    # complete lines kept while a command runs; more are dropped
RNB_N_MAX = 1000          # rnb_n count is capped here


def baseline_time_s() -> float:
    """Virtual seconds for the baseline reading taken once per rnb_c."""
    return TIME_FOR_GET_IR_VALS_S


def try_time_s(n: int = 6) -> float:
    """Virtual seconds for one request + sampling of n emitters (0.521 s for n = 6)."""
    per_emitter = ((sensing.NUMBER_OF_RB_MEASUREMENTS - 1)
                   * (TIME_FOR_GET_IR_VALS_S + DELAY_BETWEEN_RB_MEASUREMENTS_S)
                   + DELAY_BETWEEN_RB_TRANSMISSIONS_S)
    return POST_BROADCAST_DELAY_S + TIME_FOR_SET_IR_POWERS_S + n * per_emitter


def matrix_time_s(n: int = 6) -> float:
    """Virtual seconds from `rnb_c` to its result line when the first try is heard (0.523 s)."""
    return baseline_time_s() + try_time_s(n)


def failure_time_s(n: int = 6) -> float:
    """Virtual seconds from `rnb_c` to the give-up error: baseline, 5 tries, 4 pauses of 1 s."""
    return baseline_time_s() + MAX_TRIES * try_time_s(n) + (MAX_TRIES - 1) * RETRY_DELAY_S


@dataclass(frozen=True)
class Measurement:
    """The last rnb_c outcome, for the emulator's own bookkeeping and tests.

    pose: the true (R cm, theta rad, phi rad) at the last try; truth: the
    noise-free L[i, j] of that try (None if TX did not blast); matrix: the
    measured M[i, j] (row = RX sensor); attempts: tries used; ok: a line was
    printed; spurious: that line came from an unheard request.
    """

    pose: tuple[float, float, float]
    power: int
    truth: np.ndarray | None
    matrix: np.ndarray
    attempts: int
    ok: bool
    spurious: bool
    clock: float


class DropletPair:
    """RX (console) + TX (over emulated IR): the job machinery both consoles share.

    world: the World; rng: seeded numpy Generator; pose: callable returning
    the true (R_cm, theta_rad, phi_rad) at the moment of measurement.
    ``firmware_sim.consoles.make_droplet`` builds the console the world's ``[droplet] firmware``
    names.
    """

    gap_sensitive = False   # True: the console's behaviour depends on the time between commands

    def gap_open(self) -> bool:
        """Whether a command arriving now could be turned away for following the last too soon
        (a ``gap_sensitive`` console's rule); never, here."""
        return False

    def __init__(self, world: World, rng: np.random.Generator, pose: PoseFn):
        self.world = world
        self.rng = rng
        self.pose = pose
        #: the key of the next measurement's randomness (``Rig.measurement_key``); None: the
        #: one stream ``rng`` draws every measurement in turn
        self.keyer: Callable[[], list[int]] | None = None
        self.reset()

    def _rekey(self) -> None:
        """A measurement request starts: its draws (noise, losses, the console's stray lines)
        come from a generator of its own key, so a rig restarted on the same seed that is asked
        the same request at the same position draws the same numbers (docs/reliability.md)."""
        if self.keyer is not None:
            self.rng = np.random.default_rng(self.keyer())

    # -- state ---------------------------------------------------------------

    def reset(self) -> None:
        """Power-on state: empty buffers, clock 0, power 255, target [ir] tx_id, checksum off."""
        self._now = 0.0
        self._line = bytearray()
        self._pending: deque[bytes] = deque()
        self.runner = JobRunner(next_job=self._next_job)
        self._out = bytearray()
        self.power = 255 if 255 in self.world.powers else self.world.powers[-1]
        self.target_id = self.world.tx_id
        self.checksum = False
        self.last: Measurement | None = None

    def remount(self, world: World) -> None:
        """The operator swapped robots: the truth (and the ids) are now ``world``'s mounted
        pair. RX's console keeps its state; its IR target follows the swap when it named
        the TX that was on the rig (as it does after reset)."""
        if self.target_id == self.world.tx_id:
            self.target_id = world.tx_id
        self.world = world

    @property
    def clock(self) -> float:
        """Virtual seconds this device has spent since reset."""
        return self._now

    @property
    def busy(self) -> bool:
        """A command is running (its reply is not complete yet)."""
        return self.runner.busy

    # -- the Emulator interface ----------------------------------------------

    def feed(self, data: bytes) -> bytes:
        """Console input; returns the echo and any reply produced at once."""
        for byte in bytes(data):
            self._out.append(byte)                 # every received character is echoed
            if byte in (0x0D, 0x0A):
                if self._line:
                    line = bytes(self._line)
                    self._line.clear()
                    if self.runner.job is None:
                        self.runner.start(self._command(line), self._now)
                    elif len(self._pending) < MAX_PENDING_LINES:
                        self._pending.append(line)
            elif len(self._line) < BUFFER_SIZE - 1:
                self._line.append(byte)
        return self._take()

    def advance(self, dt: float) -> bytes:
        """Let dt virtual seconds pass (dt >= 0); returns the output produced meanwhile."""
        if dt < 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        target = self._now + dt
        runner = self.runner
        while runner.job is not None and runner.due <= target + EPS_S:
            self._now = max(self._now, runner.due)
            runner.poll(self._now)
        self._now = max(self._now, target)
        return self._take()

    def next_event(self) -> float | None:
        """Virtual seconds until the running command's next step; None when idle."""
        return self.runner.wait_s(self._now)

    # -- job machinery -------------------------------------------------------

    def _take(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def _next_job(self) -> Job | None:
        """The job to run when the current one ends (None: idle)."""
        if self._pending:
            return self._command(self._pending.popleft())
        return None

    def _write(self, text: str, *, checked: bool = False) -> None:
        data = text.encode("latin-1")
        if checked and self.checksum:
            data += b" *%08X" % (zlib.crc32(data) & 0xFFFFFFFF)
        self._out += data + b"\r\n"

    def _error(self, text: str) -> None:
        self._write("ERROR: " + text, checked=True)

    def _truth(self, pose: tuple[float, float, float], power: int) -> np.ndarray:
        """The noise-free matrix at ``pose`` (read-only; the last one is kept, since a sweep
        measures each pose many times and the physics is deterministic)."""
        cached = getattr(self, "_truth_cache", None)
        if cached is not None and cached[0] is self.world and cached[1] == (pose, power):
            return cached[2]
        truth = physics.brightness_matrix(self.world, *pose, power=power)
        truth.flags.writeable = False
        self._truth_cache = (self.world, (pose, power), truth)
        return truth

    def _tx_table_power(self, power: int) -> int | None:
        """The amplitude table TX blasts with for a requested power byte (None: too dim to see).

        The world tabulates the powers it was calibrated at; for any other byte
        (the 2013 console takes whatever ``atoi`` gives) TX uses the nearest
        tabulated power at or below it, and nothing below the lowest one.
        """
        below = [p for p in self.world.powers if p <= power]
        return max(below) if below else None



class ExtendedDroplet(DropletPair):
    """The 2013 measurement with this project's documented console extensions.

    Commands are parsed when they start; lines that arrive while one runs wait
    (up to MAX_PENDING_LINES). Timing: today's model (baseline, tries, 1 s retry
    pauses; no scheduling delay, no IR packet time): docs/protocol.md.
    """

    # -- commands ------------------------------------------------------------

    def _command(self, line: bytes) -> Job:
        text = line.decode("latin-1")
        word, _, args = text.partition(" ")
        handler = self._HANDLERS.get(word)
        if handler is None:
            self._write(f"\tCommand ( {word} ) not recognized.")
            return done()
        return handler(self, args)

    def _bad(self, args: str) -> Job:
        self._error(f"bad argument ( {args} )")
        return done()

    def _parse_power(self, token: str) -> int | None:
        """A power byte 0-255 in decimal, or None."""
        if not token.isdigit() or not token.isascii() or len(token) > 3:
            return None
        p = int(token)
        return p if p <= 255 else None

    def _check_power(self, power: int) -> bool:
        try:
            self.world.amplitude_model(power)
        except UntabulatedPowerError:
            self._error(f"no amplitude table for power {power}")
            return False
        return True

    def _cmd_get_id(self, args: str) -> Job:
        self._write(f"My ID is: {self.world.rx_id:04X}")
        return done()

    def _cmd_sim_clock(self, args: str) -> Job:
        self._write(f"Clock: {self._now:.3f} s")
        return done()

    def _cmd_rnb_tx(self, args: str) -> Job:
        tok = args.split()
        if len(tok) != 1:
            return self._bad(args)
        t = tok[0][2:] if tok[0][:2].lower() == "0x" else tok[0]
        if not (1 <= len(t) <= 4) or any(c not in "0123456789abcdefABCDEF" for c in t):
            return self._bad(args)
        self.target_id = int(t, 16)
        self._write(f"TX ID: {self.target_id:04X}")
        return done()

    def _cmd_rnb_pw(self, args: str) -> Job:
        tok = args.split()
        p = self._parse_power(tok[0]) if len(tok) == 1 else None
        if p is None:
            return self._bad(args)
        if self._check_power(p):
            self.power = p
            self._write(f"TX power: {p}")
        return done()

    def _cmd_rnb_ck(self, args: str) -> Job:
        tok = args.split()
        if tok not in (["0"], ["1"]):
            return self._bad(args)
        self.checksum = tok == ["1"]
        self._write("Checksum: on" if self.checksum else "Checksum: off")
        return done()

    def _cmd_rnb_c(self, args: str) -> Job:
        tok = args.split()
        if len(tok) > 1:
            return self._bad(args)
        p = self.power if not tok else self._parse_power(tok[0])
        if p is None:
            return self._bad(args)
        if not self._check_power(p):
            return done()
        return self._collect_job(p)

    def _collect_job(self, power: int) -> Job:
        yield from self._collect(power)

    def _cmd_rnb_n(self, args: str) -> Job:
        tok = args.split()
        if not 1 <= len(tok) <= 2 or not tok[0].isdigit() or not tok[0].isascii():
            return self._bad(args)
        count = min(int(tok[0]), RNB_N_MAX)
        p = self.power if len(tok) == 1 else self._parse_power(tok[1])
        if p is None:
            return self._bad(args)
        if not self._check_power(p):
            return done()
        return self._rnb_n_job(count, p)

    def _rnb_n_job(self, count: int, power: int) -> Job:
        ok = 0
        for _ in range(count):
            ok += yield from self._collect(power)
        self._write(f"RNB done: {ok}/{count}")

    def _cmd_rnb_b(self, args: str) -> Job:
        yield try_time_s(self.world.platform.n)   # broadcast "rnb_r", then blast: no reply

    def _cmd_ir_read(self, args: str) -> Job:
        self._rekey()
        v = sensing.sensor_sample(self.world, self.rng)
        yield TIME_FOR_GET_IR_VALS_S
        self._write("IR: " + " ".join(str(int(x)) for x in v))

    _HANDLERS = {
        "get_id": _cmd_get_id,
        "rnb_c": _cmd_rnb_c,
        "rnb_b": _cmd_rnb_b,
        "rnb_tx": _cmd_rnb_tx,
        "rnb_pw": _cmd_rnb_pw,
        "rnb_n": _cmd_rnb_n,
        "ir_read": _cmd_ir_read,
        "rnb_ck": _cmd_rnb_ck,
        "sim_clock": _cmd_sim_clock,
    }

    # -- the measurement -----------------------------------------------------

    def _collect(self, power: int) -> Generator[float, None, bool]:
        """One rnb_c: baseline, up to 5 tries 1 s apart, then the result or error line."""
        self._rekey()
        w = self.world
        n = w.platform.n
        baseline = None                     # taken with the first try's readings
        yield baseline_time_s()
        for attempt in range(1, MAX_TRIES + 1):
            if attempt > 1:
                yield RETRY_DELAY_S
            lost = self.rng.random() < w.ir.loss
            unheard = lost or self.target_id != w.tx_id
            yield POST_BROADCAST_DELAY_S + TIME_FOR_SET_IR_POWERS_S
            pose = tuple(float(x) for x in self.pose())
            truth = None if unheard else self._truth(pose, power)
            m, baseline = sensing.measure_matrix(w, self.rng, truth, baseline)
            yield try_time_s(n) - POST_BROADCAST_DELAY_S - TIME_FOR_SET_IR_POWERS_S
            if sensing.heard(m):
                self.last = Measurement(pose, power, truth, m, attempt, True, unheard, self._now)
                self._write(self._result_line(m, power), checked=True)
                return True
        self.last = Measurement(pose, power, truth, m, MAX_TRIES, False, False, self._now)
        self._error("Gave up hearing from other droplet.")
        return False

    def _result_line(self, m: np.ndarray, power: int) -> str:
        """The Mathematica-style result line; the matrix printed [emitter][sensor]."""
        rng_cm, bearing, heading = rnb2013.estimate(m, power)
        lam = ",".join("{" + ",".join(map(str, row)) + "}" for row in m.T.tolist())
        return ("{Range-> %f,Bearing-> %f,Heading-> %f,ID-> %u,\\[Lambda]->{%s}}"
                % (rng_cm, _deg(bearing), _deg(heading), self.world.tx_id, lam))


def _deg(rad: float) -> float:
    """main.c's ``x*180/M_PI`` in float32, as the result line prints it."""
    return rnb2013.to_degrees(rad)
