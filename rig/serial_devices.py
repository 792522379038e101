"""Serial device adapters: GantryDevice over a GRBL link, RnbDevice over the RX Droplet's console.

The engine talks to devices only through the protocols in ``rig.protocols``;
these two classes implement them over real serial links (ptys, USB adapters,
``sim://`` URLs). Tests use fakes instead.
"""

from __future__ import annotations

from typing import Any

from rig.config import RigConfig
from rig.droplet import (CommandRefused, DropletClient, EchoMismatch, LineConsumed, RnbFailed,
                         UnknownCommand)
from rig.result_line import ParseError, RnbResult
from rig.gantry import (GrblClient, GrblError, GrblProtocolError, Status, WentElsewhere,
                        near_position)
from rig.kinematics import Kinematics, MachinePos
from rig.link import Link, LinkTimeout

__all__ = ["SerialGantry", "SerialDroplet", "EchoMismatch"]


class SerialGantry:
    """GantryDevice over a GRBL link."""

    def __init__(self, link: Link, config: RigConfig):
        t = config.timeouts
        self.client = GrblClient(link, line_timeout=t.line_s, reset_timeout=t.reset_s,
                                 poll_s=t.poll_s)
        self.home_s = t.home_s
        self.tol = (1e-3, 1e-3, 1e-3)
        self._at: tuple[float, ...] | None = None   # the last position two reports agreed on
        self.moves_sent_again = 0

    @property
    def reports_asked_again(self) -> int:
        """Status reports the line garbled or lost, asked again before any counted as a fault."""
        return self.client.reports_asked_again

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
        """One ``$$`` read as {n: value} (a garbled line is missing from it: the caller reads
        again until two reads agree, then calls `use_settings`)."""
        return self.client.settings()

    def use_settings(self, settings: dict[int, float]) -> None:
        """Take the agreed settings: the position tolerance of the steps they give
        (InputError when one the host needs is missing); the homed position is checked
        against them too, never against the last read alone (one garbled digit there)."""
        self._set_tolerance(settings)
        self.client.last_settings = dict(settings)

    MOVE_TRIES = 6   # a move line garbled on the way (refused, another target) is sent again

    def home(self) -> None:
        self._at = None
        st = self.client.home(timeout=self.home_s)
        self._at = st.mpos[:3] if st is not None else None

    def move(self, target: MachinePos, timeout: float) -> Status:
        """Move and wait for Idle at `target`. A move line damaged on the wire is sent again
        (``MOVE_TRIES`` in all) when the machine's state says what happened: ``error:N``
        (GRBL refused the line: nothing moved), Idle at another position (a digit garbled into
        another valid target: the reports agree where it is), or no ``ok`` and Idle where it
        started (the line, or its end, never arrived). Nothing here needs a reset: GRBL
        knows where it is, and the reports are read until two agree."""
        t = target.as_tuple()
        last: Exception | None = None
        for k in range(self.MOVE_TRIES):
            if k:
                self.moves_sent_again += 1
            try:
                self.client.move_to(*t)
                acked = True
            except GrblError as exc:
                last = exc
                continue
            except LinkTimeout as exc:
                last, acked = exc, False
            if not acked and self._at is not None and not near_position(self._at, t, self.tol):
                try:
                    st = self.client.status_agreed()
                except GrblProtocolError:   # moving: the reports differ; wait for Idle
                    st = None
                if st is not None and st.idle and near_position(st.mpos, self._at, self.tol):
                    continue
            try:
                st = self.client.wait_idle(t, timeout=timeout, tol=self.tol, start=self._at)
            except WentElsewhere as exc:
                last = exc
                self._at = exc.status.mpos[:3]
                continue
            self._at = st.mpos[:3]
            return st
        assert last is not None
        if isinstance(last, (GrblError, GrblProtocolError, LinkTimeout)):
            raise last
        raise GrblProtocolError(str(last))

    def status(self) -> Status:
        """A status report two reads agree on (the machine is at rest when the engine asks)."""
        return self.client.status_agreed()

    def unlock(self) -> None:
        """After a soft-limit alarm: a soft reset (1.1h answers nothing until one) and ``$X``;
        the position GRBL kept stays the host's."""
        self.client.soft_reset()
        self.client.unlock()

    def recover(self) -> None:
        self._at = None
        self.client.soft_reset()
        self.home()

    def reconnect(self, total_s: float) -> None:
        self._at = None
        self.client.link.reconnect(total_s)
        self.client.link.drain(quiet_s=0.1, max_s=1.0)
        self.client.soft_reset()


class SerialDroplet:
    """RnbDevice over the RX Droplet's console."""

    def __init__(self, link: Link, config: RigConfig):
        t, m = config.timeouts, config.measure
        # DropletClient checks the echo of every command: a garbled argument (another
        # power, on firmware that atoi()s it) is discarded as EchoMismatch, never measured
        self.client = DropletClient(link, line_timeout=t.line_s, measure_timeout=t.measure_s)
        self.use_batch = m.batch
        self.want_checksum = m.checksum
        self.max_batch = m.max_batch

    START_TRIES = 5   # a garbled or lost reply during the handshake is asked again

    @property
    def repaired_lines(self) -> int:
        """Damaged result lines repaired and proven by their check (``rig.line_repair``)."""
        return self.client.repaired_lines

    @property
    def echoes_damaged(self) -> int:
        """Command echoes that came back garbled or not at all."""
        return self.client.echoes_damaged

    @property
    def terminators_sent(self) -> int:
        """Bare line ends sent for commands whose own line end was lost on the way in."""
        return self.client.terminators_sent

    def start(self) -> dict[str, Any]:
        tries = 0
        while True:
            self.client.resync_quick()
            try:
                ident = self.client.get_id()   # None: 264557f has no get_id (ID unknown)
                # a device that has checksums must end up with them on: a garbled
                # answer to rnb_ck is asked again, never taken for "not supported"
                ck = self.client.enable_checksum(True) if self.want_checksum else False
                clk = self.client.clock()
                return {"id": None if ident is None else f"{ident:04X}", "checksum": ck,
                        "clock": clk is not None}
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
            except (ParseError, LinkTimeout, CommandRefused) as exc:
                self.client.resync()
                return out + [exc] * (count - len(out))
        for _ in range(count):
            try:
                out.append(self.client.measure(power))
            except (RnbFailed, LineConsumed) as exc:   # outcome read: nothing to resync
                out.append(exc)
            except (ParseError, LinkTimeout, UnknownCommand, CommandRefused) as exc:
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
