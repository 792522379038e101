"""A serial line: open by device path or pyserial URL, read lines with deadlines, reconnect.

115200 baud 8N1. A line ends at ``\\r`` or ``\\n`` (empty lines are skipped), so
GRBL's ``\\r\\n`` and the Droplet console's echo both come out as whole lines.
Every read has a deadline; a port that vanishes raises LinkLost, and
``reconnect`` reopens the same path or URL with exponential backoff (the
emulator keeps a stable symlink that comes back after a vanish; a USB adapter
usually comes back at the same /dev path).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import serial

from analysis.errors import InputError

try:
    import termios
    _IO_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # not POSIX
    _IO_ERRORS = (serial.SerialException, OSError)

BAUDRATE = 115200
MAX_LINE = 4096  # bytes without a terminator before the buffer is cut into a line


log = logging.getLogger(__name__)


class LinkError(RuntimeError):
    """The serial line failed while in use (not the user's fault)."""


class LinkLost(LinkError):
    """The port vanished (read/write failed, device disconnected)."""


class LinkTimeout(LinkError):
    """No complete line arrived before the deadline."""


class PortGone(LinkLost):
    """A vanished port did not come back within the reconnect time (``reconnect``)."""


class PortError(InputError):
    """A port named by the user cannot be opened."""


def edit_distance(a: str, b: str, cap: int) -> int:
    """Levenshtein distance of a and b, or cap + 1 once it is known to exceed cap (how many
    bytes a noisy line garbled, lost or added between what was sent and what arrived)."""
    prev = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        cur = [i]
        for j, cb in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (ca != cb)))
        if min(cur) > cap:
            return cap + 1
        prev = cur
    return prev[-1]


def register_sim_urls() -> None:
    """Let ``serial_for_url("sim://...")`` find firmware_sim.protocol_sim."""
    if "firmware_sim" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("firmware_sim")


def open_serial(spec: str, read_timeout: float = 0.05) -> serial.SerialBase:
    """Open `spec` (a device path, ``sim://...``, ``spy://...``, ``loop://``) at 115200 8N1.

    Raises PortError (an InputError) naming the port when it cannot be opened.
    """
    if not spec:
        raise PortError("no port given")
    if spec.startswith("sim://"):
        register_sim_urls()
    try:
        return serial.serial_for_url(
            spec, baudrate=BAUDRATE, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE, timeout=read_timeout, write_timeout=2.0,
        )
    except serial.SerialException as exc:
        raise PortError(f"cannot open port {spec}: {_reason(exc)}") from None
    except (ValueError, ImportError, OSError) as exc:
        raise PortError(f"cannot open port {spec}: {exc}") from None


def _reason(exc: BaseException) -> str:
    text = str(exc)
    if exc.__cause__ is not None or exc.__context__ is not None:
        inner = exc.__cause__ or exc.__context__
        if isinstance(inner, OSError) and inner.strerror:
            return inner.strerror
    return text


class Link:
    """A line-oriented serial link with deadlines and reconnect.

    `opener(spec)` returns an open pyserial-like object (``read``, ``write``,
    ``in_waiting``, ``close``); the default is open_serial. Tests pass a fake.
    """

    def __init__(self, spec: str, opener: Callable[[str], object] | None = None,
                 name: str | None = None):
        self.spec = spec
        self.name = name or spec
        self._opener = opener or open_serial
        self._port = self._opener(spec)
        self._buf = bytearray()
        self.reconnects = 0

    # -- raw I/O -------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Write all of `data` (raises LinkLost if the port is gone)."""
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s > %r", self.name, data)
        try:
            self._port.write(data)
            flush = getattr(self._port, "flush", None)
            if flush is not None:
                flush()
        except _IO_ERRORS as exc:
            raise LinkLost(f"{self.name}: write failed: {exc}") from None

    def _read_some(self) -> bytes:
        try:
            n = self._port.in_waiting
            return self._port.read(max(1, n))
        except _IO_ERRORS as exc:
            raise LinkLost(f"{self.name}: read failed: {exc}") from None
        except TypeError:  # pyserial's read on a port closed by another thread
            raise LinkLost(f"{self.name}: port closed") from None

    def _pop_line(self) -> bytes | None:
        buf = self._buf
        while True:
            cr, lf = buf.find(b"\r"), buf.find(b"\n")
            cut = min(cr, lf) if cr >= 0 and lf >= 0 else max(cr, lf)
            if cut < 0:
                if len(buf) >= MAX_LINE:
                    line = bytes(buf[:MAX_LINE])
                    del buf[:MAX_LINE]
                    return line
                return None
            line = bytes(buf[:cut])
            del buf[:cut + 1]
            if line:
                return line

    def _pop_glued(self, glued: tuple[bytes, ...]) -> bytes | None:
        """A `glued` marker at the start of the buffer (after line ends), popped as a line."""
        buf = self._buf
        start = 0
        while start < len(buf) and buf[start] in (0x0D, 0x0A):
            start += 1
        for marker in glued:
            if buf.startswith(marker, start):
                del buf[:start + len(marker)]
                return marker
        return None

    def readline(self, timeout: float, glued: tuple[bytes, ...] = ()) -> bytes:
        """The next non-empty line (without terminator) within `timeout` s, else LinkTimeout.

        `glued`: texts a device prints without a line end; one at the start of a line is
        returned as a line of its own, even before its terminator or the next line arrives.
        """
        deadline = time.monotonic() + timeout
        while True:
            line = self._pop_glued(glued) if glued else None
            if line is None:
                line = self._pop_line()
            if line is not None:
                if log.isEnabledFor(logging.DEBUG):
                    log.debug("%s < %r", self.name, line)
                return line
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"{self.name}: no reply within {timeout:g} s")
            chunk = self._read_some()
            if chunk:
                self._buf.extend(chunk)

    def partial(self) -> bytes:
        """Bytes received after the last line end and not yet a line (a line whose end was
        lost on the wire, or is still coming)."""
        return bytes(self._buf).lstrip(b"\r\n")

    def drain(self, quiet_s: float = 0.2, max_s: float = 5.0) -> bytes:
        """Discard input until the line has been quiet for `quiet_s` s (at most `max_s`); return it."""
        got = bytearray(self._buf)
        self._buf.clear()
        end = time.monotonic() + max_s
        last = time.monotonic()
        while time.monotonic() < end:
            chunk = self._read_some()
            now = time.monotonic()
            if chunk:
                got.extend(chunk)
                last = now
            elif now - last >= quiet_s:
                break
        if got and log.isEnabledFor(logging.DEBUG):
            log.debug("%s < %r (drained)", self.name, bytes(got))
        return bytes(got)

    # -- lifecycle -----------------------------------------------------------
    def close(self) -> None:
        try:
            self._port.close()
        except _IO_ERRORS:
            pass

    def reconnect(self, total_s: float = 30.0, first_delay_s: float = 0.05,
                  max_delay_s: float = 1.0) -> None:
        """Close and reopen the same port with exponential backoff for at most `total_s` s."""
        self.close()
        self._buf.clear()
        deadline = time.monotonic() + total_s
        delay = first_delay_s
        last: Exception | None = None
        while True:
            try:
                self._port = self._opener(self.spec)
                self.reconnects += 1
                return
            except (PortError, *_IO_ERRORS) as exc:
                last = exc
            if time.monotonic() + delay > deadline:
                raise PortGone(f"{self.name}: did not come back within {total_s:g} s ({last})")
            time.sleep(delay)
            delay = min(delay * 2, max_delay_s)

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
