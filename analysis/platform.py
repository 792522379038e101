"""The robot platform: how many sensor/emitter channels, where they sit, where they point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.errors import InputError

#: The Droplet's sensor/emitter directions (deg), numbered clockwise from -30 deg
#: (the 2013 firmware's `basis` table).
DROPLET_ANGLES_DEG = (-30.0, -90.0, -150.0, 150.0, 90.0, 30.0)


def wrap_angle(a, *, half_turn: float = np.pi):
    """Wrap angles (rad) to (-pi, pi]: a float for a Python float or int, else an array
    (0-d for a numpy scalar, which keeps numpy's arithmetic downstream).

    The one angle wrap of analysis, calibration and rig. ``half_turn=180.0`` wraps degrees
    to (-180, 180] with the same arithmetic (exact for whole degrees, no trip through
    radians). A Python number takes Python's float ``%``, which rounds exactly as ``np.mod``
    does, without numpy's per-call cost (the rig wraps a few angles a point).
    """
    if type(a) is float or type(a) is int:
        w = (float(a) + half_turn) % (2.0 * half_turn) - half_turn
        return half_turn if w == -half_turn else w
    a = np.asarray(a, dtype=float)
    turn = 2.0 * half_turn
    if a.ndim == 0:
        w = np.mod(a + half_turn, turn) - half_turn
        return np.where(w == -half_turn, half_turn, w)
    # np.mod(t, turn) is t itself for 0 <= t < turn: only the others pay for the remainder
    # (a fit wraps 2e5 angles an evaluation, nearly all of them inside already)
    t = a + half_turn
    out = (t < 0.0) | (t >= turn)
    if out.any():
        t[out] = np.mod(t[out], turn)
    t -= half_turn
    return np.where(t == -half_turn, half_turn, t)


@dataclass(frozen=True)
class Platform:
    """n channels on a circle of radius ``rho_cm``; channel k points at ``angles_rad[k]``.

    Sensor k and emitter k share the same position and direction (the paper's
    assumption); ``body_diameter_cm`` bounds the centre distance from below.
    """

    n: int
    rho_cm: float
    angles_rad: tuple[float, ...]
    body_diameter_cm: float

    def __post_init__(self):
        if self.n < 3:
            raise InputError(f"platform: n must be >= 3, got {self.n}")
        if len(self.angles_rad) != self.n:
            raise InputError(f"platform: {len(self.angles_rad)} angles for n = {self.n}")
        if len(set(np.round(np.mod(self.angles_rad, 2 * np.pi), 9))) != self.n:
            raise InputError("platform: angles_deg must be n different directions")
        if not self.rho_cm > 0:
            raise InputError(f"platform: rho_cm must be > 0, got {self.rho_cm}")
        if not self.body_diameter_cm >= 2 * self.rho_cm:
            raise InputError("platform: body_diameter_cm must be >= 2 * rho_cm")

    @classmethod
    def droplet(cls) -> "Platform":
        """The Droplet: n = 6, rho = 2.0 cm, body 4.4 cm, angles -30, -90, ..., 30 deg."""
        return cls(6, 2.0, tuple(np.deg2rad(DROPLET_ANGLES_DEG)), 4.4)

    @classmethod
    def regular(cls, n: int, rho_cm: float = 2.0, body_diameter_cm: float = 4.4,
                first_deg: float = -180.0 / 6) -> "Platform":
        """n evenly spaced channels numbered clockwise from ``first_deg`` (the Droplet's scheme)."""
        step = 360.0 / n
        angles = [float(wrap_angle(np.deg2rad(first_deg - k * step))) for k in range(n)]
        return cls(n, rho_cm, tuple(angles), body_diameter_cm)

    @property
    def angles(self) -> np.ndarray:
        """Channel directions psi_k (rad), shape (n,)."""
        return np.asarray(self.angles_rad, dtype=float)

    @property
    def unit_vectors(self) -> np.ndarray:
        """(cos psi_k, sin psi_k), shape (n, 2)."""
        a = self.angles
        return np.stack([np.cos(a), np.sin(a)], axis=-1)

    def to_dict(self) -> dict:
        return {"n": self.n, "rho_cm": self.rho_cm,
                "angles_deg": [round(float(np.rad2deg(a)), 9) for a in self.angles_rad],
                "body_diameter_cm": self.body_diameter_cm}

    @classmethod
    def from_dict(cls, d: dict) -> "Platform":
        try:
            return cls(int(d["n"]), float(d["rho_cm"]),
                       tuple(float(np.deg2rad(a)) for a in d["angles_deg"]),
                       float(d.get("body_diameter_cm", 4.4)))
        except InputError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"platform: {exc}") from None
