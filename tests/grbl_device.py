"""Helpers for driving the emulated GRBL directly: bytes in, virtual time."""

import numpy as np

from firmware_sim.grbl import BANNER, Gantry

LOCK = b"[MSG:'$H'|'$X' to unlock]\r\n"


def make(**kw) -> Gantry:
    """A freshly powered gantry (banner read); ``seed`` and Gantry keywords."""
    g = Gantry(np.random.default_rng(kw.pop("seed", 0)), **kw)
    out = g.advance(0.0)
    assert out.startswith(BANNER)
    return g


def run_out(g, limit=1000.0):
    """Advance until idle; returns (virtual seconds, output)."""
    t, out = 0.0, b""
    while (ne := g.next_event()) is not None:
        out += g.advance(ne)
        t += ne
        assert t < limit
    return t, out


def unlocked(**kw) -> Gantry:
    """Unlocked with $X, not homed (the counters read 0 one pull-off from the switches)."""
    g = make(**kw)
    assert g.feed(b"$X\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"
    return g


def homed(**kw) -> Gantry:
    """Homed: the step counters agree with the axes (machine X = minus the pull-off)."""
    g = make(**kw)
    g.feed(b"$H\n")
    assert run_out(g)[1] == b"ok\r\n"
    return g
