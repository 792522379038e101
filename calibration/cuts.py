"""Which entries a fit may use: the ADC ceiling, saturation, tiny signals.

The ceiling is read from the data: saturated entries pile up at the largest
value (exactly, when the noise is added before clipping; spread over a few
counts when the entry is a difference of clipped readings, as in the 2013
firmware). A pile-up is declared when the top window holds at least
``MIN_PILE`` entries and at least ``PILE_RATIO`` times the density of the window
below it.

Cut rules (entry by entry, not row by row):
- saturated: measured >= ceiling - margin, or fitted lambda >= ceiling - margin -
  3 sd (so noise cannot select which near-ceiling entries survive), with
  margin = max(3 sd, 5 % of the ceiling);
- tiny: fitted lambda < 3 sd (readings clip at zero there, so they are biased);
- near the pole: closer than r0 + 0.5 cm to the pole of A(r) = a / (r - r0)^2 + c, where
  the family means nothing (on the rig such entries saturate unless S E is tiny).
Before a first fit exists, the measured value stands in for the fitted one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_PILE = 5
PILE_RATIO = 3.0
TOP_WINDOW = 0.03      # fraction of the maximum (at least 3 counts)
PILE_SEARCH = 2.0      # the pile's window may end this many windows below the maximum
MARGIN_FRACTION = 0.05
SD_MARGIN = 3.0
POLE_CUT_CM = 0.5


@dataclass
class Ceiling:
    """The estimated ADC ceiling (counts, None: no pile-up seen) and the evidence."""

    value: float | None
    max_value: float
    n_top: int
    top_density: float
    below_density: float

    def to_dict(self) -> dict:
        return {"ceiling": self.value, "max_entry": self.max_value, "n_in_top_window": self.n_top,
                "top_density_per_count": self.top_density, "below_density_per_count": self.below_density}


def estimate_ceiling(y: np.ndarray) -> Ceiling:
    """The ceiling from the pile-up of entries at the largest values (counts).

    The pile is looked for in windows of width w (TOP_WINDOW of the maximum m, at least 3
    counts) whose top edge lies within PILE_SEARCH windows of m: where the firmware reports a
    difference of clipped readings, the pile sits a few counts below the largest entries (the
    background reading subtracted varies), so a window anchored at m can miss it. The densest
    such window is compared with the 2 w below it. The ceiling reported is m, the largest value
    (an entry above the pile is as saturated as one in it)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    if y.size == 0:
        return Ceiling(None, float("nan"), 0, 0.0, 0.0)
    m = float(y.max())
    w = max(3.0, TOP_WINDOW * m)
    top_y = np.sort(y[y >= m - (PILE_SEARCH + 3) * w])
    best = (-1, 0, m)
    for u in np.arange(m, m - PILE_SEARCH * w - 0.5, -1.0):
        n_top = int(np.searchsorted(top_y, u, "right") - np.searchsorted(top_y, u - w, "left"))
        if n_top > best[0]:
            n_below = int(np.searchsorted(top_y, u - w, "left")
                          - np.searchsorted(top_y, u - 3 * w, "left"))
            best = (n_top, n_below, u)
    n_top, n_below, _ = best
    top_d, below_d = n_top / w, n_below / (2 * w)
    piled = n_top >= MIN_PILE and top_d >= PILE_RATIO * max(below_d, 1.0 / w)
    return Ceiling(m if piled else None, m, n_top, top_d, below_d)


def margin(ceiling: float, sd: float) -> float:
    """How far below the ceiling an entry counts as saturated (counts)."""
    return max(SD_MARGIN * sd, MARGIN_FRACTION * ceiling)


def saturated(y: np.ndarray, lam: np.ndarray | None, ceiling: float | None, sd) -> np.ndarray:
    """Entries at or near the ceiling (by measurement or by the fitted intensity)."""
    if ceiling is None:
        return np.zeros(np.shape(y), dtype=bool)
    sd = np.broadcast_to(np.asarray(sd, dtype=float), np.shape(y))
    top = ceiling - margin(ceiling, float(np.median(sd)))
    cut = np.asarray(y) >= top
    if lam is not None:
        cut |= np.asarray(lam) >= top - SD_MARGIN * sd
    return cut


def tiny(lam: np.ndarray, sd) -> np.ndarray:
    """Entries whose expected intensity is below 3 noise sd."""
    return np.asarray(lam) < SD_MARGIN * np.asarray(sd)


def near_pole(r: np.ndarray, power: np.ndarray, amplitude_models: dict) -> np.ndarray:
    """Entries closer than r0 + POLE_CUT_CM to their amplitude model's pole (families with r0)."""
    out = np.zeros(np.shape(r), dtype=bool)
    for p, model in amplitude_models.items():
        r0 = model.params.get("r0")
        if r0 is not None:
            out |= (power == p) & (r < r0 + POLE_CUT_CM)
    return out
