"""Rig kinematics: machine positions (X mm, Y deg, Z deg, encoder mm) <-> pose (R cm, theta, phi).

From docs/architecture.md ("Gantry kinematics")::

    R_cm     = r_at_home_cm + X_mm / 10       (or the encoder instead of X)
    a_rx_deg = Y - rx_zero_deg                a_tx_deg = Z - tx_zero_deg
    theta    = -a_rx                          phi      = a_tx - a_rx

Machine travel after homing: X in [-$130, 0], Y in [-$131, 0], Z in [-$132, 0]
(GRBL's soft limits). Homing leaves each axis at minus the pull-off ($27, as
whole steps) on a stock GRBL build, or at 0 when the build sets the origin
there (HOMING_FORCE_SET_ORIGIN: ``[OPT:]`` carries ``Z``): `Kinematics.home`.
The settings come from the controller's ``$$`` (rig.gantry.GrblClient.settings);
`Kinematics` refuses a table that lacks one it needs. A requested pose lands on the nearest whole step ($100 steps/mm, $101/$102
steps/deg: 0.9 deg a step); a rotation is taken modulo 360 deg and placed
nearest the middle of its travel, so any angle fits when the travel spans at
least 360 deg. Angles are radians in Pose, wrapped to (-pi, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from analysis.errors import InputError
from analysis.platform import wrap_angle
from rig.config import PLANNING_SETTINGS, Mount

#: The GRBL settings the host needs, with what they are.
REQUIRED_SETTINGS = {
    100: "X steps/mm", 101: "Y steps/deg", 102: "Z steps/deg",
    110: "X max rate", 111: "Y max rate", 112: "Z max rate",
    120: "X acceleration", 121: "Y acceleration", 122: "Z acceleration",
    130: "X max travel", 131: "Y max travel", 132: "Z max travel",
}


class LimitError(InputError):
    """A pose the rig cannot reach (outside the travel limits)."""


def wrap_deg(d: float) -> float:
    """Wrap degrees to (-180, 180] (``analysis.platform.wrap_angle``)."""
    return float(wrap_angle(d, half_turn=180.0))


def wrap_rad(a: float) -> float:
    """Wrap radians to (-pi, pi] (``analysis.platform.wrap_angle``)."""
    return float(wrap_angle(a))


@dataclass(frozen=True)
class Pose:
    """TX relative to RX: centre distance R (cm), bearing theta and heading phi (rad)."""

    range_cm: float
    theta: float
    phi: float

    @classmethod
    def from_deg(cls, range_cm: float, theta_deg: float, phi_deg: float) -> "Pose":
        return cls(float(range_cm), wrap_rad(math.radians(theta_deg)), wrap_rad(math.radians(phi_deg)))

    @property
    def theta_deg(self) -> float:
        return math.degrees(self.theta)

    @property
    def phi_deg(self) -> float:
        return math.degrees(self.phi)


@dataclass(frozen=True)
class MachinePos:
    """GRBL machine coordinates: X (mm), Y = RX motor (deg), Z = TX motor (deg)."""

    x_mm: float
    y_deg: float
    z_deg: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x_mm, self.y_deg, self.z_deg)


@dataclass(frozen=True)
class Placement:
    """Where a requested pose lands: the commanded machine position and the real (quantised) pose."""

    requested: Pose
    real: Pose
    machine: MachinePos
    steps: tuple[int, int, int]


class Kinematics:
    """Mount offsets plus GRBL settings ($100-$102 steps per unit, $110-$122 rates and
    accelerations, $130-$132 travel, $27 pull-off).

    ``settings``: the controller's ``$$`` (None: the planning assumptions of
    rig.config, for dry runs); ``origin_at_home``: the build sets machine zero at
    the homed position (``[OPT:]`` has ``Z``)."""

    def __init__(self, mount: Mount | None = None, settings: dict[int, float] | None = None, *,
                 origin_at_home: bool = False):
        self.mount = mount or Mount()
        s = dict(PLANNING_SETTINGS if settings is None else settings)
        missing = [n for n in REQUIRED_SETTINGS if n not in s]
        if missing:
            n = missing[0]
            raise InputError(f"GRBL setting ${n} ({REQUIRED_SETTINGS[n]}) is missing from the "
                             f"gantry's settings ({len(missing)} missing)")
        bad = [n for n in REQUIRED_SETTINGS if not (math.isfinite(s[n]) and s[n] > 0)]
        if bad:
            raise InputError(f"GRBL setting ${bad[0]} ({REQUIRED_SETTINGS[bad[0]]}) = {s[bad[0]]!r}: "
                             "the host needs a positive value")
        self.settings = s
        self.steps_per_unit = (s[100], _whole_steps_per_rev(s[101]), _whole_steps_per_rev(s[102]))
        self.travel = (s[130], s[131], s[132])
        self.origin_at_home = bool(origin_at_home)

    @property
    def home(self) -> MachinePos:
        """Where ``$H`` leaves the machine (`home_position`)."""
        return home_position(self.settings, origin_at_home=self.origin_at_home)

    # -- forward -----------------------------------------------------------------
    def pose_of(self, x_mm: float, y_deg: float, z_deg: float,
                enc_x_mm: float | None = None) -> Pose:
        """The pose at machine position (X, Y, Z); R from the encoder when given."""
        x = x_mm if enc_x_mm is None else enc_x_mm
        a_rx = y_deg - self.mount.rx_zero_deg
        a_tx = z_deg - self.mount.tx_zero_deg
        return Pose(self.mount.r_at_home_cm + x / 10.0,
                    wrap_rad(math.radians(-a_rx)), wrap_rad(math.radians(a_tx - a_rx)))

    # -- inverse -----------------------------------------------------------------
    def _rotary(self, axis: int, raw_deg: float, what: str) -> tuple[int, float]:
        spu, travel = self.steps_per_unit[axis], self.travel[axis]
        centre = -travel / 2.0
        base = centre + wrap_deg(raw_deg - centre)
        best = None
        for k in (0, -1, 1, -2, 2):
            steps = round((base + 360.0 * k) * spu)
            pos = steps / spu
            if -travel - 1e-9 <= pos <= 1e-9:
                # nearest mid-travel; a tie (half a turn either way) goes to the lower
                # position, so the same angle always lands on the same steps
                key = (round(abs(pos - centre), 6), pos)
                if best is None or key < best[0]:
                    best = (key, steps, pos)
        if best is None:
            raise LimitError(f"{what} = {wrap_deg(raw_deg):.3f} deg: no position of the "
                             f"{'YZ'[axis - 1]} axis within its travel [-{travel:g}, 0] deg")
        return best[1], best[2]

    def _linear(self, range_cm: float) -> tuple[int, float] | None:
        """(steps, X mm) of the nearest whole step for range R (cm); None outside X's travel."""
        spu_x = self.steps_per_unit[0]
        sx = round((range_cm - self.mount.r_at_home_cm) * 10.0 * spu_x)
        x = sx / spu_x
        return (sx, x) if -self.travel[0] - 1e-9 <= x <= 1e-9 else None

    def place(self, pose: Pose) -> Placement:
        """The nearest whole-step machine position for `pose` (LimitError if out of travel)."""
        linear = self._linear(pose.range_cm)
        if linear is None:
            lo = self.mount.r_at_home_cm - self.travel[0] / 10.0
            raise LimitError(f"R = {pose.range_cm:g} cm is outside the travel "
                             f"({lo:g} to {self.mount.r_at_home_cm:g} cm)")
        sx, x = linear
        a_rx = -math.degrees(pose.theta)
        a_tx = math.degrees(pose.phi) + a_rx
        sy, y = self._rotary(1, self.mount.rx_zero_deg + a_rx, "RX turn (-theta)")
        sz, z = self._rotary(2, self.mount.tx_zero_deg + a_tx, "TX turn (phi - theta)")
        machine = MachinePos(x, y, z)
        return Placement(requested=pose, real=self.pose_of(x, y, z), machine=machine,
                         steps=(sx, sy, sz))

    def machine_of(self, poses) -> list[tuple[float, float, float] | None]:
        """``place(pose).machine`` as a tuple for each pose (None where out of travel), each
        axis solved once per distinct value: a candidate table repeats its ranges and angles."""
        xs: dict[float, float | None] = {}
        ys: dict[float, float | None] = {}
        zs: dict[float, float | None] = {}

        def x_of(r):
            linear = self._linear(r)
            return None if linear is None else linear[1]

        def rot(axis, raw):
            try:
                return self._rotary(axis, raw, "")[1]
            except LimitError:
                return None

        out: list[tuple[float, float, float] | None] = []
        for pose in poses:
            a_rx = -math.degrees(pose.theta)
            a_tx = math.degrees(pose.phi) + a_rx
            ry, rz = self.mount.rx_zero_deg + a_rx, self.mount.tx_zero_deg + a_tx
            if pose.range_cm not in xs:
                xs[pose.range_cm] = x_of(pose.range_cm)
            if ry not in ys:
                ys[ry] = rot(1, ry)
            if rz not in zs:
                zs[rz] = rot(2, rz)
            m = (xs[pose.range_cm], ys[ry], zs[rz])
            out.append(None if None in m else m)
        return out

    # -- timing ------------------------------------------------------------------
    def move_time(self, a: MachinePos, b: MachinePos) -> float:
        """Seconds for a rapid from `a` to `b`: trapezoidal profile ($110-$112 per min, $120-$122 per s^2),
        the slowest axis sets the time."""
        s = self.settings
        t = 0.0
        for i, d in enumerate((b.x_mm - a.x_mm, b.y_deg - a.y_deg, b.z_deg - a.z_deg)):
            t = max(t, trapezoid_time(abs(d), s[110 + i] / 60.0, s[120 + i]))
        return t


def _whole_steps_per_rev(steps_per_deg: float) -> float:
    """A rotary axis has a whole number of (micro)steps a turn; `$$` prints 3 decimals
    (400/360 shows as 1.111), so snap to n/360 when n is within 0.5 of a whole number."""
    n = steps_per_deg * 360.0
    return round(n) / 360.0 if abs(n - round(n)) < 0.5 else steps_per_deg


def _lround(x: float) -> int:
    """C lround (half away from zero), as GRBL converts positions to steps."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def home_position(settings: dict[int, float], *, origin_at_home: bool) -> MachinePos:
    """Where ``$H`` leaves the machine: minus the pull-off $27 in whole steps on each axis
    (stock GRBL, limits.c), or 0 when the build sets the origin at home (``Z`` in ``[OPT:]``)."""
    if origin_at_home:
        return MachinePos(0.0, 0.0, 0.0)
    pull = settings.get(27, 0.0)
    spu = (settings[100], _whole_steps_per_rev(settings[101]), _whole_steps_per_rev(settings[102]))
    return MachinePos(*(_lround(-pull * u) / u for u in spu))


def trapezoid_time(distance: float, vmax: float, accel: float) -> float:
    """Time (s) to travel `distance` from rest to rest with speed limit `vmax` and acceleration `accel`."""
    if distance <= 0:
        return 0.0
    if vmax <= 0 or accel <= 0:
        return math.inf
    if distance <= vmax * vmax / accel:
        return 2.0 * math.sqrt(distance / accel)
    return distance / vmax + vmax / accel
