"""firmware_sim.emulator: what the virtual clock credits for the wall time a host sat idle."""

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


def _idle_credit(monkeypatch, idle_s: float) -> float:
    """The virtual seconds a 2013-console rig credits for ``idle_s`` wall seconds between
    two feeds of the Droplet with nothing pending."""
    wall = _Wall()
    monkeypatch.setattr(emulator.time, "monotonic", wall)
    rig = Rig(seed=3)
    assert rig._gap_clock                       # the default world's console counts the gaps
    while rig.step():
        pass
    rig.feed("droplet", b"\n")
    while rig.step():
        pass
    before = rig.now
    wall.t += idle_s
    rig.feed("droplet", b"\n")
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
