"""firmware_sim.emulator: what the virtual clock credits for the wall time a host sat idle
before a Droplet command (the 264557f console's 5-tick rule makes a host's pauses matter)."""

from __future__ import annotations

import pytest

from firmware_sim import emulator
from firmware_sim.emulator import IDLE_MIN_S, IDLE_QUANTUM_S, Rig


class _Wall:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _idle_credit(monkeypatch, idle_s: float, virtual_gap_s: float = 0.0,
                 device: str = "droplet") -> float:
    """The virtual seconds a 2013-console rig credits for ``idle_s`` wall seconds between
    an empty command line (a command to the 5-tick rule) and the next line fed to ``device``,
    nothing pending, ``virtual_gap_s`` of virtual time run in between."""
    wall = _Wall()
    monkeypatch.setattr(emulator.time, "monotonic", wall)
    rig = Rig(seed=3)
    assert rig._gap_clock                       # the default world's console counts the gaps
    while rig.step():
        pass
    rig.feed("droplet", b"\n")
    while rig.step():
        pass
    rig.advance(virtual_gap_s)
    before = rig.now
    wall.t += idle_s
    rig.feed(device, b"\n")
    return rig.now - before


@pytest.mark.parametrize("idle_s, quanta", [
    (0.0, 0), (0.009, 0), (IDLE_MIN_S - 1e-4, 0),      # the host's own processing
    (0.0196, 2), (0.0199, 2), (0.0203, 2), (0.0240, 2),  # a 20 ms pause, either side of it
    (0.0985, 10), (0.1015, 10),                          # a 0.1 s drain
    (0.3012, 30),
])
def test_a_pause_credits_the_nearest_quanta_whichever_side_of_its_length_it_lands(
        monkeypatch, idle_s, quanta):
    assert _idle_credit(monkeypatch, idle_s) == pytest.approx(quanta * IDLE_QUANTUM_S,
                                                               abs=1e-9)


def test_a_pause_that_changes_nothing_the_console_does_is_not_credited(monkeypatch):
    """Five ticks already past (a measurement's reply comes 105 ticks after its command), a
    pause of seconds (a fit between sweeps) leaves virtual time alone; so does one before a
    line to the gantry, whose firmware does not count the gaps."""
    assert _idle_credit(monkeypatch, 0.0196) == pytest.approx(0.02, abs=1e-9)
    assert _idle_credit(monkeypatch, 5.4, virtual_gap_s=0.006) == 0.0
    assert _idle_credit(monkeypatch, 0.3, device="gantry") == 0.0
