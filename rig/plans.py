"""Sweep plans: generators of Point records (pose, power, repeats, metadata).

A plan never talks to a device: the engine moves to each point's pose and takes
`repeats` matrices there, and ``dry_run`` walks the same generator to check
the travel limits and estimate the real rig's time. A plan is rebuilt from its
name and parameters (stored in start.json), so a resumed run sees exactly the
same points.

Built-in plans (docs/rig.md, the plans); psi_k are the sensor/emitter angles:

- ``sensor``: R in 13/18/23/28 cm, theta over (-180, 180] in 0.9 deg steps, TX
  held so emitter k points at RX (phi = theta + pi - psi_k): the TX motor stays
  fixed while RX turns.
- ``emitter``: roles swapped: theta = psi_k (sensor k points at TX), phi over
  the full circle so beta of emitter 0 goes over (-180, 180] in 0.9 deg steps.
- ``amplitude``: R 8..30 cm in 2 mm steps for each of the 36 (sensor i,
  emitter j) pairs aligned in turn: theta = psi_i, phi = theta + pi - psi_j.
- ``amplitude-low``: the same at power 250, R 4.6..14 cm.
- ``range`` / ``bearing`` / ``heading``: validation (Figs. 5-7) with the
  paper's counts (250 / 150 / 125 a position).
- ``grid``: a TOML file of ranges (see ``grid_from_toml``).
- ``points``: an explicit list of ``[range_cm, theta_deg, phi_deg, power, repeats, sweep]``
  (the designed calibration's rounds, ``lab.calibrate``); visited in the list's order.

``scale`` in (0, 1] shrinks a plan for quick runs: every swept (continuous)
axis keeps about that fraction of its values (the ends included), discrete axes
(the ranges of sensor/emitter, the 36 pairs) are kept, and repeats become
max(1, round(repeats * scale)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from analysis.durations import format_duration
from analysis.errors import InputError
from rig.tomlfile import load_toml
from rig.kinematics import Kinematics, LimitError, MachinePos, Pose, wrap_deg

#: Sensor/emitter k points at PSI_DEG[k] (docs/architecture.md: the firmware's basis table).
PSI_DEG = (-30.0, -90.0, -150.0, 150.0, 90.0, 30.0)
FULL_POWER = 255
LOW_POWER = 250
#: One matrix on the paper's firmware (cu-droplet 264557f): its result line starts 0.750 s after
#: ``rnb_c`` and takes ~17 ms to print (docs/protocol.md, "Timing"); the extended console's
#: matrix is shorter (0.52 s). docs/performance.md compares the dry run with the rig's time.
SECONDS_PER_MATRIX = 0.77
RETRY_FRACTION = 0.03       # dry-run budget: share of IR requests that go unheard (TX's IR loss)
RETRY_SECONDS = 1.61        # an unheard try: 1000 ticks' pause, then the request and readings again


@dataclass(frozen=True)
class Point:
    """One plan position: take `repeats` matrices at `pose` with emitter power `power`."""

    index: int
    pose: Pose
    power: int
    repeats: int
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Plan:
    """A named, parameterised, re-iterable sequence of Points."""

    name: str
    params: dict[str, Any]
    build: Callable[[dict[str, Any]], Iterator[Point]]

    def points(self) -> Iterator[Point]:
        return self.build(self.params)

    def __iter__(self) -> Iterator[Point]:
        return self.points()


@dataclass(frozen=True)
class PlanSpec:
    """A registered plan: its generator, one-line help and default parameters."""

    name: str
    help: str
    build: Callable[[dict[str, Any]], Iterator[Point]]
    defaults: dict[str, Any]


# -- helpers ---------------------------------------------------------------------
def _thin(values: list[float], scale: float) -> list[float]:
    """About `scale` of `values`, evenly spread, first and last kept."""
    if scale >= 1.0 or len(values) <= 2:
        return list(values)
    k = max(2, int(round(len(values) * scale)))
    idx = sorted(set(np.linspace(0, len(values) - 1, k).round().astype(int).tolist()))
    return [values[i] for i in idx]


def _repeats(p: dict[str, Any]) -> int:
    return max(1, int(round(p["repeats"] * min(1.0, p["scale"]))))


def _steps(start: float, stop: float, step: float) -> list[float]:
    """start, start+step, ..., stop (inclusive within 1e-9), computed without drift."""
    n = int(math.floor((stop - start) / step + 1e-9))
    if n > MAX_GRID_POINTS:
        raise InputError(f"a step of {step!r} from {start!r} to {stop!r} makes {n} values")
    return [round(start + k * step, 10) for k in range(n + 1)]


def circle_deg(step_deg: float) -> list[float]:
    """Angles over (-180, 180] in `step_deg` steps, ending at 180."""
    n = int(round(360.0 / step_deg))
    if n > MAX_GRID_POINTS:
        raise InputError(f"step_deg {step_deg!r} makes {n} angles")
    return [round(180.0 - step_deg * (n - 1 - k), 10) for k in range(n)]


def _seq(points: Iterator[tuple[Pose, int, int, dict[str, Any]]]) -> Iterator[Point]:
    for i, (pose, power, repeats, meta) in enumerate(points):
        yield Point(index=i, pose=pose, power=power, repeats=repeats, metadata=meta)


# -- calibration plans -----------------------------------------------------------
def _sensor(p: dict[str, Any]) -> Iterator[Point]:
    thetas = _thin(circle_deg(p["step_deg"]), p["scale"])
    reps = _repeats(p)

    def gen():
        for r in p["ranges_cm"]:
            for k in p["emitters"]:
                for t in thetas:
                    phi = wrap_deg(t + 180.0 - PSI_DEG[k])
                    yield (Pose.from_deg(r, t, phi), p["power"], reps,
                           {"sweep": "sensor", "aligned_emitter": int(k)})
    return _seq(gen())


def _emitter(p: dict[str, Any]) -> Iterator[Point]:
    betas = _thin(circle_deg(p["step_deg"]), p["scale"])
    reps = _repeats(p)

    def gen():
        for r in p["ranges_cm"]:
            for k in p["sensors"]:
                theta = PSI_DEG[k]
                for b in betas:
                    phi = wrap_deg(theta + 180.0 - PSI_DEG[0] - b)
                    yield (Pose.from_deg(r, theta, phi), p["power"], reps,
                           {"sweep": "emitter", "aligned_sensor": int(k)})
    return _seq(gen())


def _amplitude(p: dict[str, Any]) -> Iterator[Point]:
    ranges = _thin(_steps(p["r_min_cm"], p["r_max_cm"], p["r_step_cm"]), p["scale"])
    reps = _repeats(p)

    def gen():
        pair = 0
        for i in range(len(PSI_DEG)):
            for j in range(len(PSI_DEG)):
                theta = PSI_DEG[i]
                phi = wrap_deg(theta + 180.0 - PSI_DEG[j])
                order = ranges if pair % 2 == 0 else ranges[::-1]  # serpentine: short X moves
                for r in order:
                    yield (Pose.from_deg(r, theta, phi), p["power"], reps,
                           {"sweep": p["sweep"], "aligned_sensor": i, "aligned_emitter": j})
                pair += 1
    return _seq(gen())


# -- validation plans ------------------------------------------------------------
def _range(p: dict[str, Any]) -> Iterator[Point]:
    """Fig. 5: R steps at a fixed orientation; closer than ``near_below_cm`` the emitters
    run at ``near_power`` (the paper's low-power near range, where full power saturates)."""
    ranges = _thin(_steps(p["r_min_cm"], p["r_max_cm"], p["r_step_cm"]), p["scale"])
    reps = _repeats(p)
    return _seq((Pose.from_deg(r, p["theta_deg"], p["phi_deg"]),
                 p["near_power"] if r < p["near_below_cm"] else p["power"], reps,
                 {"sweep": "range"}) for r in ranges)


def _bearing(p: dict[str, Any]) -> Iterator[Point]:
    thetas = _thin(circle_deg(p["step_deg"]), p["scale"])
    reps = _repeats(p)

    def phi_for(t: float) -> float:
        return wrap_deg(t + 180.0) if p["phi_deg"] is None else p["phi_deg"]
    return _seq((Pose.from_deg(p["range_cm"], t, phi_for(t)), p["power"], reps,
                 {"sweep": "bearing"}) for t in thetas)


def _heading(p: dict[str, Any]) -> Iterator[Point]:
    phis = _thin(circle_deg(p["step_deg"]), p["scale"])
    reps = _repeats(p)
    return _seq((Pose.from_deg(p["range_cm"], p["theta_deg"], f), p["power"], reps,
                 {"sweep": "heading"}) for f in phis)


def _grid(p: dict[str, Any]) -> Iterator[Point]:
    rs = _thin(p["range_cm"], p["scale"])
    ts = _thin(p["theta_deg"], p["scale"])
    fs = _thin(p["phi_deg"], p["scale"])
    reps = _repeats(p)
    return _seq((Pose.from_deg(r, t, f), p["power"], reps, {"sweep": p["sweep"]})
                for r in rs for t in ts for f in fs)


def _points(p: dict[str, Any]) -> Iterator[Point]:
    """The listed points in order; ``scale`` keeps about that fraction of them."""
    rows = _thin(list(p["points"]), p["scale"])
    return _seq((Pose.from_deg(r, t, f), int(pw), max(1, int(round(n * min(1.0, p["scale"])))),
                 {"sweep": str(kind)}) for r, t, f, pw, n, kind in rows)


def check_points(points: Any) -> list[list[Any]]:
    """An explicit points list as JSON keeps it; an InputError naming the first bad row."""
    if not isinstance(points, list) or not points:
        raise InputError("points: must be a non-empty list of [range_cm, theta_deg, phi_deg, "
                         "power, repeats, sweep]")
    out = []
    for k, row in enumerate(points):
        ok = isinstance(row, (list, tuple)) and len(row) == 6
        if ok:
            r, t, f, pw, n, kind = row
            nums = all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                       for v in (r, t, f))
            ints = all(isinstance(v, int) and not isinstance(v, bool) for v in (pw, n))
            ok = nums and ints and 0 <= pw <= 255 and n >= 1 and r > 0 and isinstance(kind, str)
        if not ok:
            raise InputError(f"points[{k}]: expected [range_cm > 0, theta_deg, phi_deg, power "
                             f"0..255, repeats >= 1, sweep name], got {row!r}")
        out.append([float(r), float(t), float(f), int(pw), int(n), str(kind)])
    return out


_COMMON = {"power": FULL_POWER, "scale": 1.0}
PLANS: dict[str, PlanSpec] = {s.name: s for s in [
    PlanSpec("sensor", "sensor model: theta over the circle, an emitter pointed at RX", _sensor,
             {**_COMMON, "repeats": 5, "ranges_cm": [13.0, 18.0, 23.0, 28.0], "step_deg": 0.9,
              "emitters": [0]}),
    PlanSpec("emitter", "emitter model: phi over the circle, a sensor pointed at TX", _emitter,
             {**_COMMON, "repeats": 5, "ranges_cm": [13.0, 18.0, 23.0, 28.0], "step_deg": 0.9,
              "sensors": [0]}),
    PlanSpec("amplitude", "amplitude model: R 8-30 cm for each aligned sensor/emitter pair",
             _amplitude, {**_COMMON, "repeats": 3, "r_min_cm": 8.0, "r_max_cm": 30.0,
                          "r_step_cm": 0.2, "sweep": "amplitude"}),
    PlanSpec("amplitude-low", "near-range amplitude model at power 250: R 4.6-14 cm",
             _amplitude, {**_COMMON, "power": LOW_POWER, "repeats": 3, "r_min_cm": 4.6,
                          "r_max_cm": 14.0, "r_step_cm": 0.2, "sweep": "amplitude-low"}),
    PlanSpec("range", "range validation (Fig. 5): R over 1.5-4.5 robot diameters, "
             "power 250 below 12 cm", _range,
             {**_COMMON, "repeats": 250, "r_min_cm": 6.6, "r_max_cm": 19.8, "r_step_cm": 0.6,
              "theta_deg": 0.0, "phi_deg": 180.0, "near_power": LOW_POWER,
              "near_below_cm": 12.0}),
    PlanSpec("bearing", "bearing validation (Fig. 6): theta over the circle, TX facing RX",
             _bearing, {**_COMMON, "repeats": 150, "range_cm": 15.0, "step_deg": 5.0,
                        "phi_deg": None}),
    PlanSpec("heading", "heading validation (Fig. 7): phi over the circle", _heading,
             {**_COMMON, "repeats": 125, "range_cm": 15.0, "step_deg": 5.0, "theta_deg": 0.0}),
    PlanSpec("grid", "a grid of R, theta, phi from a TOML file (--grid FILE)", _grid,
             {**_COMMON, "repeats": 10, "sweep": "grid", "range_cm": None,
              "theta_deg": [0.0], "phi_deg": [180.0]}),
    PlanSpec("points", "an explicit list of poses, powers and repeats (the designed calibration)",
             _points, {**_COMMON, "repeats": 1, "points": None}),
]}


def plan_names() -> list[str]:
    return list(PLANS)


def get_spec(name: str) -> PlanSpec:
    try:
        return PLANS[name]
    except KeyError:
        raise InputError(f"unknown plan {name!r} (known: {', '.join(PLANS)})") from None


def make_plan(name: str, *, repeats: int | None = None, scale: float | None = None,
              power: int | None = None, grid: dict[str, Any] | str | Path | None = None,
              **options: Any) -> Plan:
    """Build a plan by name. `grid` (a dict or a TOML path) is required for ``grid``;
    other keyword options override the plan's defaults (unknown ones are an InputError)."""
    spec = get_spec(name)
    params = dict(spec.defaults)
    if name == "grid":
        if grid is None:
            raise InputError("plan 'grid' needs a grid file (--grid FILE)")
        params.update(grid if isinstance(grid, dict) else grid_from_toml(grid))
    elif grid is not None:
        raise InputError(f"--grid is only for plan 'grid', not {name!r}")
    for k, v in options.items():
        if k not in params:
            raise InputError(f"plan {name!r} has no option {k!r} (options: {', '.join(params)})")
        params[k] = v
    if repeats is not None:
        params["repeats"] = repeats
    if scale is not None:
        params["scale"] = scale
    if power is not None:
        params["power"] = power
    _check_common(params)
    return Plan(name=name, params=params, build=spec.build)


def plan_from_params(name: str, params: dict[str, Any]) -> Plan:
    """Rebuild a plan exactly from the parameters stored in start.json."""
    spec = get_spec(name)
    p = dict(spec.defaults)
    p.update(params)
    _check_common(p)
    plan = Plan(name=name, params=p, build=spec.build)
    try:                                  # start.json is a file: its parameters may be anything
        for _ in plan.points():
            pass
    except InputError as exc:
        raise InputError(f"plan {name!r}: {exc}") from None
    except (TypeError, ValueError, KeyError, IndexError, ArithmeticError) as exc:
        raise InputError(f"plan {name!r}: the recorded parameters make no plan ({exc})") from None
    return plan


def _check_common(p: dict[str, Any]) -> None:
    r = p["repeats"]
    if isinstance(r, bool) or not isinstance(r, int) or r < 1:
        raise InputError(f"repeats: must be a whole number >= 1, got {r!r}")
    pw = p["power"]
    if isinstance(pw, bool) or not isinstance(pw, int) or not 0 <= pw <= 255:
        raise InputError(f"power: must be a whole number 0..255, got {pw!r}")
    s = p["scale"]
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0 < s <= 1:
        raise InputError(f"scale: must be in (0, 1], got {s!r}")
    if "points" in p:
        p["points"] = check_points(p["points"])


# -- grid files ------------------------------------------------------------------
_GRID_KEYS = {"name", "range_cm", "theta_deg", "phi_deg", "repeats", "power"}
MAX_GRID_POINTS = 1_000_000   # positions a grid may have (a typo in a step must not hang)


def _axis(key: str, value: Any) -> list[float]:
    """A grid axis: a number, a list of numbers, or a table {start, stop, step} (stop inclusive)."""
    def num(v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{where}: expected a number, got {v!r}")
        return float(v)

    if isinstance(value, dict):
        extra = set(value) - {"start", "stop", "step"}
        if extra:
            raise InputError(f"{key}.{sorted(extra)[0]}: unknown key (use start, stop, step)")
        for k in ("start", "stop", "step"):
            if k not in value:
                raise InputError(f"{key}.{k}: missing")
        start, stop, step = (num(value[k], f"{key}.{k}") for k in ("start", "stop", "step"))
        if step <= 0:
            raise InputError(f"{key}.step: must be > 0, got {step:g}")
        if stop < start:
            raise InputError(f"{key}.stop: must be >= start ({start:g}), got {stop:g}")
        count = math.floor((stop - start) / step + 1e-9) + 1
        if count > MAX_GRID_POINTS:
            raise InputError(f"{key}: {count:.3g} values (start {start:g}, stop {stop:g}, "
                             f"step {step:g}); at most {MAX_GRID_POINTS} a grid")
        return _steps(start, stop, step)
    if isinstance(value, list):
        if not value:
            raise InputError(f"{key}: empty list")
        return [num(v, f"{key}[{i}]") for i, v in enumerate(value)]
    return [num(value, key)]


def grid_from_dict(data: dict[str, Any]) -> dict[str, Any]:
    """Validate a grid table into plan parameters (InputError naming the key)."""
    for k in data:
        if k not in _GRID_KEYS:
            raise InputError(f"{k}: unknown key (known: {', '.join(sorted(_GRID_KEYS))})")
    if "range_cm" not in data:
        raise InputError("range_cm: missing (a number, a list, or {start, stop, step})")
    out: dict[str, Any] = {"range_cm": _axis("range_cm", data["range_cm"])}
    for k in ("theta_deg", "phi_deg"):
        if k in data:
            out[k] = _axis(k, data[k])
    if "name" in data:
        if not isinstance(data["name"], str) or not data["name"]:
            raise InputError(f"name: expected a non-empty string, got {data['name']!r}")
        out["sweep"] = data["name"]
    total = math.prod(len(out.get(k, [0.0])) for k in ("range_cm", "theta_deg", "phi_deg"))
    if total > MAX_GRID_POINTS:
        raise InputError(f"range_cm x theta_deg x phi_deg: {total} positions; "
                         f"at most {MAX_GRID_POINTS} a grid")
    for k, lo, hi in (("repeats", 1, None), ("power", 0, 255)):
        if k in data:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
                rng = f">= {lo}" if hi is None else f"{lo}..{hi}"
                raise InputError(f"{k}: expected a whole number {rng}, got {v!r}")
            out[k] = v
    return out


def grid_from_toml(path: str | Path) -> dict[str, Any]:
    """Read a grid file (InputError naming the file and the key)."""
    return load_toml(path, "grid file", grid_from_dict)


# -- dry run ---------------------------------------------------------------------
@dataclass(frozen=True)
class DryRun:
    """What a plan would do on the real rig."""

    plan: str
    positions: int
    measurements: int
    move_s: float
    measure_s: float
    retry_s: float
    violations: list[tuple[int, str]]

    @property
    def total_s(self) -> float:
        return self.move_s + self.measure_s + self.retry_s

    def lines(self) -> list[str]:
        out = [f"plan: {self.plan}",
               f"positions: {self.positions}",
               f"measurements: {self.measurements}",
               f"rig time: {format_duration(self.total_s)} (moves {format_duration(self.move_s)}, "
               f"matrices {format_duration(self.measure_s)}, retries budget "
               f"{format_duration(self.retry_s)})"]
        if self.violations:
            out.append(f"out of travel: {len(self.violations)} point(s)")
            out += [f"  point {i}: {msg}" for i, msg in self.violations[:10]]
        else:
            out.append("limits: all points within travel")
        return out


def dry_run(plan: Plan, kin: Kinematics) -> DryRun:
    """Walk `plan`: check every pose against the travel, add up moves (trapezoidal, from home),
    SECONDS_PER_MATRIX a matrix and a retries budget."""
    pos = MachinePos(0.0, 0.0, 0.0)
    home = pos
    move_s = 0.0
    n_pos = n_meas = 0
    bad: list[tuple[int, str]] = []
    for pt in plan.points():
        n_pos += 1
        n_meas += pt.repeats
        try:
            place = kin.place(pt.pose)
        except LimitError as exc:
            bad.append((pt.index, str(exc)))
            continue
        move_s += kin.move_time(pos, place.machine)
        pos = place.machine
    move_s += kin.move_time(home, MachinePos(-kin.travel[0], -kin.travel[1], -kin.travel[2]))
    measure_s = n_meas * SECONDS_PER_MATRIX
    retry_s = n_meas * RETRY_FRACTION * RETRY_SECONDS
    return DryRun(plan.name, n_pos, n_meas, move_s, measure_s, retry_s, bad)


def check_travel(plan: Plan, kin: Kinematics) -> DryRun:
    """`dry_run(plan, kin)`, or InputError naming the first point out of travel."""
    check = dry_run(plan, kin)
    if check.violations:
        i, msg = check.violations[0]
        raise InputError(f"plan {plan.name!r}: {len(check.violations)} point(s) out of "
                         f"travel, first: point {i}: {msg}")
    return check
