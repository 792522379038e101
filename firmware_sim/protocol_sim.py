"""pyserial URL handler ``sim://``: in-process ports on a shared Rig.

After ``serial.protocol_handler_packages.append("firmware_sim")``::

    serial.serial_for_url("sim://droplet?rig=NAME&world=FILE&seed=N", timeout=1)
    serial.serial_for_url("sim://gantry?rig=NAME", timeout=1)

Ports with the same ``rig`` name (default ``default``) share one Rig (world,
clock, both devices). Options, used when the rig is created (giving different
ones for an existing rig is an error): ``world`` (TOML path), ``seed``,
``speedup``, ``realtime=1``, ``fault=DEVICE.KEY=VALUE`` (repeatable; a bare
``KEY=VALUE`` means this port's device).

Virtual time: a read that would block advances the rig's clock to its next
event instead of sleeping (``in_waiting`` advances one event when nothing is
buffered), and a write from a host that has read everything first advances
one event (the host was waiting: a ``?`` poll loop sees a move finish); it
sleeps only when nothing at all is pending, up to the timeout.
Opening a port does what opening a real one does: the gantry resets (the
Arduino's DTR auto-reset) and prints its banner; the Droplet keeps its state. Port-vanish faults raise SerialException on reads and writes; the port
can be reopened once ``port_return_s`` wall seconds have passed.
"""

from __future__ import annotations

import threading
import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from .emulator import Rig
from .faults import DEVICES

_LOCK = threading.Lock()
_RIGS: dict[str, tuple[Rig, tuple]] = {}
_VANISHED: dict[tuple[str, str], tuple[float, int]] = {}   # (rig, device) -> (return wall time, generation)
_GENERATION: dict[tuple[str, str], int] = {}
_IDLE_SLEEP_S = 0.005


def get_rig(name: str = "default", world=None, seed=None, speedup=None, realtime=False,
            faults=()) -> Rig:
    """The shared Rig called ``name``, created with these options if new."""
    key = (None if world is None else str(world), seed, speedup, bool(realtime), tuple(faults))
    with _LOCK:
        entry = _RIGS.get(name)
        if entry is None:
            rig = Rig(world, seed, speedup=speedup, realtime=realtime, faults=list(faults) or None)
            _RIGS[name] = (rig, key)
            return rig
        rig, made = entry
        given = [k is not None and k != () and k is not False for k in key]
        if any(g and key[i] != made[i] for i, g in enumerate(given)):
            raise SerialException(f"sim:// rig {name!r} already exists with other options")
        return rig


def release_rig(name: str | None = None) -> None:
    """Forget the rig ``name`` (all rigs if None); open ports keep theirs."""
    with _LOCK:
        names = list(_RIGS) if name is None else [name]
        for n in names:
            _RIGS.pop(n, None)
            for dev in DEVICES:
                _VANISHED.pop((n, dev), None)


class Serial(SerialBase):
    """A serial port onto one device of a shared in-process Rig."""

    BAUDRATES = (9600, 19200, 38400, 57600, 115200, 230400)

    def __init__(self, *args, **kwargs):
        self._rig: Rig | None = None
        self._device = ""
        self._rig_name = "default"
        self._buf = bytearray()
        self._gen = 0
        super().__init__(*args, **kwargs)

    # -- opening
    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        opts = self._parse(self.port)
        rig = get_rig(**opts)
        key = (self._rig_name, self._device)
        with _LOCK:
            gone = _VANISHED.get(key)
            if gone is not None:
                if time.monotonic() < gone[0]:
                    raise SerialException(f"could not open port {self.port}: device not present")
                del _VANISHED[key]
                rig.reconnect(self._device)
            self._gen = _GENERATION.get(key, 0)
        self._rig = rig
        self._buf.clear()
        rig.opened(self._device)
        self.is_open = True

    def _parse(self, url: str) -> dict:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "sim":
            raise SerialException(f"expected sim://gantry or sim://droplet, got {url!r}")
        device = parts.netloc or parts.path.strip("/")
        if device not in DEVICES:
            raise SerialException(f"sim://: unknown device {device!r} (gantry or droplet)")
        self._device = device
        opts: dict = {"faults": []}
        try:
            for k, values in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items():
                v = values[-1]
                if k == "rig":
                    self._rig_name = v or "default"
                elif k == "world":
                    opts["world"] = v
                elif k == "seed":
                    opts["seed"] = int(v)
                elif k == "speedup":
                    opts["speedup"] = float(v)
                elif k == "realtime":
                    opts["realtime"] = v not in ("", "0", "false", "no")
                elif k == "fault":
                    for item in values:
                        name = item.split("=", 1)[0]
                        opts["faults"].append(item if "." in name else f"{device}.{item}")
                else:
                    raise ValueError(f"unknown option {k!r}")
        except ValueError as e:
            raise SerialException(f"sim://: {e}") from None
        opts["faults"] = tuple(opts["faults"])
        opts["name"] = self._rig_name
        return opts

    def close(self) -> None:
        self.is_open = False
        self._rig = None
        self._buf.clear()

    def _reconfigure_port(self) -> None:
        pass

    # -- state checks
    def _check(self) -> Rig:
        if not self.is_open or self._rig is None:
            raise PortNotOpenError()
        if _GENERATION.get((self._rig_name, self._device), 0) != self._gen:
            raise SerialException("device reports readiness to read but returned no data "
                                  "(device disconnected or multiple access on port?)")
        return self._rig

    def _vanish(self, rig: Rig) -> None:
        key = (self._rig_name, self._device)
        rig.disconnect(self._device)
        ret = rig.faults[self._device].return_s
        with _LOCK:
            _GENERATION[key] = _GENERATION.get(key, 0) + 1
            _VANISHED[key] = (float("inf") if ret is None else time.monotonic() + ret, _GENERATION[key])

    def _pull(self, rig: Rig) -> None:
        data = rig.read(self._device)
        if data:
            self._buf += data

    # -- I/O
    @property
    def in_waiting(self) -> int:
        rig = self._check()
        with rig.lock:
            self._pull(rig)
            if not self._buf:
                if rig.virtual:
                    rig.step()
                else:
                    rig.sync()
                self._pull(rig)
        return len(self._buf)

    def _wait_for(self, done) -> None:
        """Advance/sleep until ``done()`` or the timeout; raises if the port vanished."""
        rig = self._check()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        while True:
            with rig.lock:
                self._pull(rig)
                if done():
                    return
                if rig.virtual:
                    if rig.step():
                        continue
                    wait = _IDLE_SLEEP_S
                else:
                    rig.sync()
                    self._pull(rig)
                    if done():
                        return
                    w = rig.wall_wait()
                    wait = _IDLE_SLEEP_S if w is None else min(max(w, 0.0), 0.05)
            if self._timeout == 0:
                return
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                wait = min(wait, left)
            time.sleep(wait)
            self._check()

    def read(self, size: int = 1) -> bytes:
        self._wait_for(lambda: len(self._buf) >= size)
        n = min(size, len(self._buf))
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        expected = bytes(expected)

        def found():
            return expected in self._buf or (size is not None and len(self._buf) >= size)
        self._wait_for(found)
        i = self._buf.find(expected)
        n = len(self._buf) if i < 0 else i + len(expected)
        if size is not None:
            n = min(n, size)
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def readline(self, size: int = -1) -> bytes:
        return self.read_until(b"\n", None if size is None or size < 0 else size)

    def write(self, data) -> int:
        """Send bytes. Virtual mode: a host that has read everything was waiting,
        so the rig first runs to its next event (as the pty loop does)."""
        rig = self._check()
        data = to_bytes(data)
        with rig.lock:
            if rig.virtual:
                self._pull(rig)
                if not self._buf:
                    rig.step()
            else:
                rig.sync()
            vanish = rig.feed(self._device, data)
        if vanish:
            self._vanish(rig)
        return len(data)

    def reset_input_buffer(self) -> None:
        rig = self._check()
        with rig.lock:
            self._pull(rig)
            self._buf.clear()

    def reset_output_buffer(self) -> None:
        self._check()

    @property
    def out_waiting(self) -> int:
        self._check()
        return 0

    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
