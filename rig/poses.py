"""The calibration's pose tables and the order the gantry visits them in.

``point_table`` lays out the four calibration kinds of pose (``sensor``, ``emitter``,
``amplitude``, ``amplitude-low``) at any resolution, ``general_table`` poses with both tables
turned freely; ``candidates()`` is what the designed calibration chooses among and
``first_round()`` its coarse round 0. ``tour`` orders positions for short moves (nearest
neighbour, then 2-opt), and ``round_points`` / ``round_plan`` turn a table with repeats into the
``points`` plan the engine runs. Angles in degrees, ranges in cm, as the plans.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from rig.kinematics import Kinematics, Pose, trapezoid_time, wrap_deg
from rig.plans import (FULL_POWER, LOW_POWER, PSI_DEG, RETRY_FRACTION, RETRY_SECONDS,
                       SECONDS_PER_MATRIX, circle_deg, make_plan)

#: A matrix on the real rig: the firmware's time and the share of requests asked again.
SECONDS_PER_MATRIX_WITH_RETRIES = SECONDS_PER_MATRIX + RETRY_FRACTION * RETRY_SECONDS
#: Candidates: the paper's kinds of points at finer steps (the paper: 0.9 deg, 4 ranges, 2 mm).
CANDIDATE_ANGLE_STEP_DEG = 0.6
CANDIDATE_RANGES_CM = (10.0, 14.0, 18.0, 22.0, 26.0, 30.0)
CANDIDATE_R_STEP_CM = 0.1
AMPLITUDE_R_CM = {FULL_POWER: (8.0, 30.0), LOW_POWER: (4.6, 14.0)}
#: ... and general poses: both tables turned freely, every (theta, phi) on this grid at each
#: range of its power. A matrix there sees each sensor and each emitter off its axis at once.
GENERAL_ANGLE_STEP_DEG = 15.0
GENERAL_RANGES_CM = {FULL_POWER: (10.0, 14.0, 18.0, 22.0, 26.0, 30.0),
                     LOW_POWER: (5.0, 6.5, 8.0, 10.0, 12.0, 14.0)}
GENERAL_KINDS = {FULL_POWER: "general", LOW_POWER: "general-low"}
#: Round 0: angles every 15 deg at two ranges; each of the 36 pairs a power aligned at one of
#: four distances, cycled so that every unit meets all four (A_p has three constants; the
#: nearest pins its pole r0, which the near-range relative error needs); docs/calibration.md
#: says why one distance a pair and not all four.
FIRST_ANGLE_STEP_DEG = 15.0
FIRST_RANGES_CM = (14.0, 26.0)
FIRST_AMPLITUDE_R_CM = {FULL_POWER: (12.0, 16.0, 22.0, 30.0), LOW_POWER: (5.0, 7.5, 10.0, 14.0)}
#: The tour's 2-opt stops after this many passes over the path (it converges in a few).
TOUR_PASSES = 50



def point_table(*, angle_step_deg: float, ranges_cm, amplitude_r: dict,
                cycled: bool = False) -> pd.DataFrame:
    """Poses of the four calibration kinds: ``sensor`` (theta over the circle, emitter 0 facing
    RX), ``emitter`` (sensor 0 facing TX, beta over the circle), ``amplitude`` /
    ``amplitude-low`` (each aligned pair at the listed distances, one power each). ``cycled``:
    pair (i, j) at one distance only, the ((i + j) mod n)-th of the n listed, so every sensor
    and every emitter still meets every distance."""
    rows = []
    ang = circle_deg(angle_step_deg)
    for r in ranges_cm:
        for t in ang:
            rows.append(("sensor", r, t, wrap_deg(t + 180.0 - PSI_DEG[0]), FULL_POWER))
        for b in ang:
            t = PSI_DEG[0]
            rows.append(("emitter", r, t, wrap_deg(t + 180.0 - PSI_DEG[0] - b), FULL_POWER))
    for power, kind in ((FULL_POWER, "amplitude"), (LOW_POWER, "amplitude-low")):
        rs = tuple(amplitude_r[power])
        for i in range(len(PSI_DEG)):
            for j in range(len(PSI_DEG)):
                t = PSI_DEG[i]
                for r in ((rs[(i + j) % len(rs)],) if cycled and rs else rs):
                    rows.append((kind, r, t, wrap_deg(t + 180.0 - PSI_DEG[j]), power))
    return pd.DataFrame(rows, columns=["kind", "range_cm", "theta_deg", "phi_deg", "power"])


def general_table(*, angle_step_deg: float, ranges_cm: dict) -> pd.DataFrame:
    """General poses: every (theta, phi) on the grid at each listed range of each power."""
    ang = circle_deg(angle_step_deg)
    rows = [(GENERAL_KINDS[power], r, t, f, power)
            for power, rs in ranges_cm.items() for r in rs for t in ang for f in ang]
    return pd.DataFrame(rows, columns=["kind", "range_cm", "theta_deg", "phi_deg", "power"]
                        ).astype({"range_cm": float, "theta_deg": float, "phi_deg": float,
                                  "power": int})


def candidates() -> pd.DataFrame:
    """The candidate poses at the design's resolution: the four calibration kinds and the
    general poses."""
    amp = {p: np.round(np.arange(lo, hi + 1e-9, CANDIDATE_R_STEP_CM), 3).tolist()
           for p, (lo, hi) in AMPLITUDE_R_CM.items()}
    kinds = point_table(angle_step_deg=CANDIDATE_ANGLE_STEP_DEG, ranges_cm=CANDIDATE_RANGES_CM,
                        amplitude_r=amp)
    general = general_table(angle_step_deg=GENERAL_ANGLE_STEP_DEG, ranges_cm=GENERAL_RANGES_CM)
    return pd.concat([kinds, general], ignore_index=True)


def first_round() -> pd.DataFrame:
    """Round 0: the coarse space-filling design (one matrix a pose)."""
    return point_table(angle_step_deg=FIRST_ANGLE_STEP_DEG, ranges_cm=FIRST_RANGES_CM,
                       amplitude_r=FIRST_AMPLITUDE_R_CM, cycled=True).assign(repeats=1)


def machine_positions(kin: Kinematics, table: pd.DataFrame) -> np.ndarray:
    """(C, 3) machine positions (X mm, Y deg, Z deg); NaN where out of travel."""
    out = np.full((len(table), 3), np.nan)
    rows = table[["range_cm", "theta_deg", "phi_deg"]].to_numpy(float)
    for k, m in enumerate(kin.machine_of(Pose.from_deg(r, t, f) for r, t, f in rows)):
        if m is not None:
            out[k] = m
    return out


_trapezoid = np.vectorize(trapezoid_time, otypes=[float])


def move_times(kin: Kinematics, a, B: np.ndarray) -> np.ndarray:
    """Rapid-move times (s) from machine position ``a`` (3,) to each row of ``B`` (C, 3)."""
    s = kin.settings
    t = np.zeros(len(B))
    for ax in range(3):
        t = np.maximum(t, _trapezoid(np.abs(B[:, ax] - a[ax]), s[110 + ax] / 60.0, s[120 + ax]))
    return t


def tour(kin: Kinematics, machine: np.ndarray, start=None) -> list[int]:
    """An order of the positions from the gantry's home (or the machine position ``start``)
    with short moves: nearest neighbour, then segment reversals (2-opt) while one shortens
    the path (the moves are symmetric)."""
    n = len(machine)
    stops = np.vstack([np.zeros(3) if start is None else np.asarray(start, float), machine])
    D = np.stack([move_times(kin, a, stops) for a in stops])       # (n + 1, n + 1) s
    path = np.asarray([0] + [k + 1 for k in _nearest_neighbour(D)])
    for _ in range(TOUR_PASSES):
        improved = False
        for i in range(1, n):
            # reverse path[i..j]: the moves into path[i] and out of path[j] change
            j = np.arange(i + 1, n + 1)
            after = np.append(path[i + 2:], -1)             # path[j + 1], -1 past the end
            out_old = np.where(after >= 0, D[path[j], np.maximum(after, 0)], 0.0)
            out_new = np.where(after >= 0, D[path[i], np.maximum(after, 0)], 0.0)
            gain = D[path[i - 1], path[i]] + out_old - D[path[i - 1], path[j]] - out_new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                path[i:j[k] + 1] = path[i:j[k] + 1][::-1].copy()
                improved = True
        if not improved:
            break
    return [int(k) - 1 for k in path[1:]]


def _nearest_neighbour(D: np.ndarray) -> list[int]:
    """The nearest-neighbour order of stops 1..n of the move times ``D`` (s) from stop 0, the
    gantry's home, as positions 0..n-1."""
    left = np.ones(len(D), dtype=bool)
    left[0] = False
    order, here = [], 0
    for _ in range(len(D) - 1):
        here = int(np.argmin(np.where(left, D[here], np.inf)))
        left[here] = False
        order.append(here - 1)
    return order


def round_points(kin: Kinematics, table: pd.DataFrame, start=None) -> list[list[Any]]:
    """The ``points`` plan rows of a round (table with repeats), in tour order (from home, or
    the machine position ``start``)."""
    order = tour(kin, machine_positions(kin, table), start)
    t = table.iloc[order]
    return [[float(r.range_cm), float(r.theta_deg), float(r.phi_deg), int(r.power), int(r.repeats),
             str(r.kind)] for r in t.itertuples()]


def round_plan(points: list[list[Any]]):
    return make_plan("points", points=points)
