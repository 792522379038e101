"""Serve a Rig's two devices on real ptys (one poll loop, one thread).

Each device gets a pty pair (raw mode) and a stable symlink ``<dir>/<device>``
to the current slave, which a host opens like any serial port:
``serial.Serial(path, 115200, timeout=...)``. The server keeps no slave fd
open, so the master reports POLLHUP while no host has the port open; that is
how it sees a host open the port (and, unless the host speaks first within
``GREET_DELAY_S``, lets the gantry show its banner: pyserial flushes input on
open, so a banner written earlier would be lost).

When a port vanishes (fault injection) its master is closed, so the host's
reads and writes fail, and the symlink is removed; when it returns, a new pty
is created and the symlink re-pointed (``Rig.reconnect``: the gantry resets).

Time: in virtual mode the loop reads what the host sent, then, while no input
is waiting and no port is backed up, jumps the rig from event to event. With
a pacer it sleeps until the next event is due in wall time.
"""

from __future__ import annotations

import errno
import os
import pty
import select
import time
import tty

from .emulator import Rig
from .faults import DEVICES

READ_CHUNK = 65536
BACKLOG_LIMIT = 64 * 1024    # bytes pending to one port before virtual time waits
STEP_BATCH = 256             # virtual-time events run between two polls
STEP_BUDGET_S = 0.005        # wall seconds spent stepping between two polls
WRITE_CHUNK = 4096           # while stepping, output is written once this much is pending
                             # (one write, one host wake-up, for many lines)
ATTACH_POLL_S = 0.02         # how often a port nobody has open is checked
GREET_DELAY_S = 0.1          # wall seconds after a host opens a port until the banner

_HUP = select.POLLHUP | select.POLLERR | select.POLLNVAL


class PtyPort:
    """One device's pty master and its symlink ``link``."""

    def __init__(self, link: str):
        self.link = link
        self.master: int | None = None
        self.pending = bytearray()
        self.attached = False            # a host has the slave open
        self.greet_at: float | None = None
        self.heard = False               # the host sent bytes since it opened the port
        self.returns_at: float | None = None
        self.gone_for_good = False

    @property
    def is_open(self) -> bool:
        return self.master is not None

    def open(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        self.master = master
        self.attached = False
        self.greet_at = None
        self.pending.clear()
        tmp = f"{self.link}.{os.getpid()}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(name, tmp)
        os.replace(tmp, self.link)

    def close(self) -> None:
        try:
            os.unlink(self.link)
        except FileNotFoundError:
            pass
        if self.master is not None:
            try:
                os.close(self.master)
            except OSError:
                pass
        self.master = None
        self.attached = False
        self.greet_at = None
        self.pending.clear()

    def check_attached(self) -> bool:
        """True once a host has the slave open (no POLLHUP on the master)."""
        p = select.poll()
        p.register(self.master, select.POLLIN)
        ev = p.poll(0)
        return not (ev and ev[0][1] & _HUP)

    def flush(self) -> None:
        """Write as much pending output as the pty takes now."""
        while self.pending and self.master is not None:
            try:
                n = os.write(self.master, self.pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EIO):
                    return
                raise
            del self.pending[:n]


class PtyServer:
    """Serve ``rig`` on ptys with symlinks in ``directory`` (which must exist)."""

    def __init__(self, rig: Rig, directory: str):
        self.rig = rig
        self.directory = directory
        self.ports = {d: PtyPort(os.path.join(directory, d)) for d in DEVICES}
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._stopping = False

    @property
    def paths(self) -> dict[str, str]:
        """The stable symlink path of each device."""
        return {d: p.link for d, p in self.ports.items()}

    def open(self) -> None:
        for port in self.ports.values():
            port.open()

    def stop(self) -> None:
        """Ask the loop to return (thread- and signal-safe)."""
        self._stopping = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def close(self) -> None:
        for port in self.ports.values():
            port.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    # -- the loop
    def serve(self) -> None:
        """Run until ``stop()``."""
        rig = self.rig
        while not self._stopping:
            now_wall = time.monotonic()
            self._housekeeping(now_wall)
            if not rig.virtual:
                rig.sync()
            self._collect()
            busy = any(len(p.pending) > BACKLOG_LIMIT for p in self.ports.values())
            poller = select.poll()
            poller.register(self._wake_r, select.POLLIN)
            fds = {}
            for dev, port in self.ports.items():
                if port.is_open and port.attached:
                    fds[port.master] = dev
                    poller.register(port.master,
                                    select.POLLIN | (select.POLLOUT if port.pending else 0))
            timeout = self._timeout(now_wall, busy)
            events = poller.poll(None if timeout is None else max(timeout, 0.0) * 1000.0)
            got_input = False
            for fd, ev in events:
                if fd == self._wake_r:
                    try:
                        os.read(self._wake_r, 4096)
                    except OSError:
                        pass
                    continue
                dev = fds.get(fd)
                if dev is None:
                    continue
                port = self.ports[dev]
                if ev & select.POLLOUT:
                    port.flush()
                if ev & (select.POLLIN | select.POLLHUP):
                    try:
                        data = os.read(fd, READ_CHUNK)
                    except OSError:
                        data = b""
                    if data:
                        got_input = True
                        port.heard = True
                        if rig.feed(dev, data):
                            self._vanish(dev)
                            continue
                if ev & _HUP and not ev & select.POLLIN:
                    port.attached = False          # the host closed the port
            if rig.virtual and not got_input and not busy:
                self._run_virtual()

    def _timeout(self, now_wall: float, busy: bool) -> float | None:
        rig = self.rig
        cands = []
        for port in self.ports.values():
            if port.returns_at is not None:
                cands.append(port.returns_at - now_wall)
            if port.is_open and not port.attached:
                cands.append(ATTACH_POLL_S)
            if port.greet_at is not None:
                cands.append(port.greet_at - now_wall)
        if rig.virtual:
            if not busy and rig.next_event() is not None:
                cands.append(0.0)
        else:
            w = rig.wall_wait()
            if w is not None:
                cands.append(w)
        return min(cands) if cands else None

    def _housekeeping(self, now_wall: float) -> None:
        for dev, port in self.ports.items():
            if port.returns_at is not None and now_wall >= port.returns_at:
                port.returns_at = None
                port.open()
                self.rig.reconnect(dev)
            if port.is_open and not port.attached and port.check_attached():
                port.attached = True
                port.heard = False
                port.greet_at = now_wall + GREET_DELAY_S
            if port.greet_at is not None and now_wall >= port.greet_at:
                port.greet_at = None
                if not port.heard and port.attached:
                    self.rig.greet(dev)

    def _run_virtual(self) -> None:
        """Jump through events until output piles up or the budget is spent."""
        rig = self.rig
        t_end = time.monotonic() + STEP_BUDGET_S
        for _ in range(STEP_BATCH):
            if not rig.step():
                break
            if any(rig.has_output(d) for d in DEVICES):
                self._collect(write=False)
                if any(len(p.pending) >= WRITE_CHUNK for p in self.ports.values()):
                    self._write_pending()
                if any(len(p.pending) > BACKLOG_LIMIT // 4 for p in self.ports.values()):
                    break
            if time.monotonic() > t_end:
                break
        self._collect()

    def _collect(self, write: bool = True) -> None:
        for dev, port in self.ports.items():
            data = self.rig.read(dev)
            if data and port.is_open:
                port.pending += data
        if write:
            self._write_pending()

    def _write_pending(self) -> None:
        for port in self.ports.values():
            if port.pending:
                port.flush()

    def _vanish(self, dev: str) -> None:
        port = self.ports[dev]
        port.close()
        self.rig.disconnect(dev)
        ret = self.rig.faults[dev].return_s
        if ret is None:
            port.gone_for_good = True
        else:
            port.returns_at = time.monotonic() + ret
