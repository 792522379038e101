"""The forward model (eqs. 1-4): pose (R, theta, phi) -> brightness matrix L[i, j].

i = RX sensor, j = TX emitter. Vectorised over any batch shape of poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.platform import Platform, wrap_angle


@dataclass(frozen=True)
class PairGeometry:
    """Per (sensor i, emitter j) pair, shape (..., n, n): incidence alpha, emission beta (rad,
    signed, wrapped), distance r (cm), and the unit vector of r_ij (..., n, n, 2)."""

    alpha: np.ndarray
    beta: np.ndarray
    r: np.ndarray
    r_hat: np.ndarray


def sensor_directions(platform: Platform, sensor_offset_rad=None) -> np.ndarray:
    """Where each RX sensor points (rad): psi_i plus its per-unit angular offset."""
    psi = platform.angles
    return psi if sensor_offset_rad is None else psi + np.asarray(sensor_offset_rad, dtype=float)


def emitter_skews(platform: Platform, emitter_offset_rad=None) -> np.ndarray:
    """Each TX emitter's per-unit pointing offset (rad): it points at psi_j + e_j, turned with
    the TX (zeros when the models carry none)."""
    return np.zeros(platform.n) if emitter_offset_rad is None else np.asarray(emitter_offset_rad,
                                                                              dtype=float)


def pair_geometry(platform: Platform, R, theta, phi, sensor_offset_rad=None,
                  emitter_offset_rad=None) -> PairGeometry:
    """Eqs. 1-3: r_ij = R + rho j-hat - rho i-hat (sensor i to emitter j), and its angles
    (alpha from sensor i's direction psi_i + o_i, beta from emitter j's phi + psi_j + e_j)."""
    R, theta, phi = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (R, theta, phi)))
    rho, psi = platform.rho_cm, platform.angles
    ihat = platform.unit_vectors                                   # (n, 2)
    jang = phi[..., None] + psi                                     # (..., n)
    jhat = np.stack([np.cos(jang), np.sin(jang)], axis=-1)          # (..., n, 2)
    Rvec = np.stack([R * np.cos(theta), R * np.sin(theta)], axis=-1)  # (..., 2)
    rij = Rvec[..., None, None, :] + rho * jhat[..., None, :, :] - rho * ihat[:, None, :]
    r = np.hypot(rij[..., 0], rij[..., 1])
    direction = np.arctan2(rij[..., 1], rij[..., 0])                # (..., n_i, n_j)
    alpha = wrap_angle(direction - sensor_directions(platform, sensor_offset_rad)[:, None])
    beta = wrap_angle(direction + np.pi - (jang + emitter_skews(platform, emitter_offset_rad))[..., None, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        r_hat = rij / r[..., None]
    return PairGeometry(alpha, beta, r, r_hat)


def pair_geometry_of(platform: Platform, R, theta, phi, i, j, sensor_offset_rad=None,
                     emitter_offset_rad=None):
    """Eqs. 1-3 for one (sensor i, emitter j) pair per pose (all arrays broadcast together):
    (alpha, beta, r, r_hat) with r_hat of shape (..., 2)."""
    rho = platform.rho_cm
    psi = platform.angles
    sdir = sensor_directions(platform, sensor_offset_rad)
    jang = phi + psi[j]
    rx = R * np.cos(theta) + rho * (np.cos(jang) - np.cos(psi[i]))
    ry = R * np.sin(theta) + rho * (np.sin(jang) - np.sin(psi[i]))
    r = np.hypot(rx, ry)
    direction = np.arctan2(ry, rx)
    alpha = wrap_angle(direction - sdir[i])
    beta = wrap_angle(direction + np.pi - jang - emitter_skews(platform, emitter_offset_rad)[j])
    with np.errstate(invalid="ignore", divide="ignore"):
        r_hat = np.stack([rx / r, ry / r], axis=-1)
    return alpha, beta, r, r_hat


def brightness(models, R, theta, phi, power: int = 255) -> np.ndarray:
    """Eq. 4: lambda_ij = g_i h_j S(alpha_ij) E(beta_ij) A(r_ij), shape (..., n, n), counts."""
    g = pair_geometry(models.platform, R, theta, phi, getattr(models, "sensor_offset_rad", None),
                      getattr(models, "emitter_offset_rad", None))
    lam = models.sensor(g.alpha) * models.emitter(g.beta) * models.amplitude(g.r, power)
    lam = np.real(lam)
    sg, eg = getattr(models, "sensor_gain", None), getattr(models, "emitter_gain", None)
    if sg is not None:
        lam = lam * np.asarray(sg)[:, None]
    if eg is not None:
        lam = lam * np.asarray(eg)[None, :]
    return lam
