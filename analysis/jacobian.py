"""The forward model (eqs. 1-4) with its Jacobian with respect to the pose (R, theta, phi).

The geometry is differentiated by hand: with r_ij = R (cos theta, sin theta) + rho j-hat
- rho i-hat written as the complex number z = r e^{i d} (d its direction),

    dz / z = dr / r + i dd,   d alpha = dd,   d beta = dd - d phi,

and the models S, E, A by their own ``value_and_slope`` (closed form for the published
families, a complex step S'(a) = Im S(a + ih) / h for the others: ``analysis.models``).
Then d lambda = g_i h_j (S' E A d alpha + S E' A d beta + S E A' dr). Values agree with
``analysis.forward.brightness``.
"""

from __future__ import annotations

import numpy as np

from analysis.models import complex_step
from analysis.platform import wrap_angle


def _slopes(model, call):
    """x -> (f(x), f'(x)): the model's own ``value_and_slope``, or a complex step through
    ``call`` for a stand-in without a model object."""
    if model is not None and hasattr(model, "value_and_slope"):
        return model.value_and_slope
    return lambda x: complex_step(call, x)


class PoseJacobian:
    """lambda_ij and d lambda_ij / d(R, theta, phi) for one ModelSet, on flat batches.

    Constants of the platform and per-unit gains are computed once; ``evaluate`` takes
    poses of shape (M,) and returns arrays of shape (M, n*n) (row-major: i = RX sensor,
    j = TX emitter).
    """

    def __init__(self, models):
        self.models = models
        p = models.platform
        self.n = p.n
        self.rho = float(p.rho_cm)
        psi = p.angles
        self.psi = psi
        offset = getattr(models, "sensor_offset_rad", None)
        sdir = psi if offset is None else psi + np.asarray(offset, dtype=float)
        # sensor positions rho i-hat, and the turn by minus each sensor's direction, as complex
        # numbers shaped to broadcast against (M, n_i, n_j)
        self.ei = (self.rho * np.exp(1j * psi))[None, :, None]
        self.turn_i = np.exp(-1j * sdir)[None, :, None]
        self.sdir = sdir[None, :, None]
        eoff = getattr(models, "emitter_offset_rad", None)
        # where each emitter points relative to the TX's heading: psi_j plus its skew
        self.edir = psi if eoff is None else psi + np.asarray(eoff, dtype=float)
        sg = getattr(models, "sensor_gain", None)
        eg = getattr(models, "emitter_gain", None)
        gain = np.ones((self.n, self.n))
        if sg is not None:
            gain = gain * np.asarray(sg, dtype=float)[:, None]
        if eg is not None:
            gain = gain * np.asarray(eg, dtype=float)[None, :]
        self.gain = None if sg is None and eg is None else gain.reshape(1, self.n * self.n)
        self._sensor = _slopes(getattr(models, "sensor_model", None), models.sensor)
        self._emitter = _slopes(getattr(models, "emitter_model", None), models.emitter)
        self._amps = {}
        self.turns = _turn_permutations(psi)

    def _amp_slope(self, p: int):
        f = self._amps.get(p)
        if f is None:
            table = getattr(self.models, "amplitude_models", None)
            model = table.get(p) if isinstance(table, dict) else None
            models = self.models
            if model is None:   # let the ModelSet raise its own error for an unknown power
                models.amplitude(np.ones(1), p)
            f = _slopes(model, lambda x: models.amplitude(x, p))
            self._amps[p] = f
        return f

    def _amplitude(self, r, power):
        """A(r) and A'(r) for r (M, n, n) with power a scalar or (M,) ints."""
        pw = np.asarray(power)
        if pw.ndim == 0 or np.all(pw == pw.flat[0]):
            return self._amp_slope(int(pw.flat[0]))(r)
        a = np.empty(r.shape)
        da = np.empty(r.shape)
        for p in np.unique(pw):
            sel = pw == p
            a[sel], da[sel] = self._amp_slope(int(p))(r[sel])
        return a, da

    def evaluate_turns(self, R, theta, phi, power=255):
        """lambda (M, n, n*n) at the headings phi + 2 pi k / n, k = 0..n-1, from one evaluation:
        turning the TX by one channel spacing moves every emitter onto its neighbour's place,
        so each turn is a permutation of the emitter columns (the per-unit gains stay put).
        None when the channels are not evenly spaced."""
        if self.turns is None:
            return None
        M, n = R.shape[0], self.n
        base = self.evaluate(R, theta, phi, power, jacobian=False, gain=False).reshape(M, n, n)
        lam = base[:, :, self.turns].transpose(0, 2, 1, 3).reshape(M, n, n * n)
        return lam if self.gain is None else lam * self.gain

    def evaluate(self, R, theta, phi, power=255, jacobian: bool = True, gain: bool = True):
        """lambda (M, n*n) counts and, if asked, (dR, dtheta, dphi): counts per cm, per rad.

        R, theta, phi: float arrays (M,); ``gain``: apply the per-unit gains (False: the bare
        models, as if every unit were nominal). Vectors of the plane are complex numbers here:
        z_ij = R e^{i theta} + rho e^{i(phi + psi_j)} - rho e^{i psi_i} is r_ij, and
        dz / z = dr / r + i d(arg z) gives both derivatives of the geometry at once."""
        n, rho = self.n, self.rho
        M = R.shape[0]
        et = np.exp(1j * theta)[:, None, None]                         # (M, 1, 1)
        ej = np.exp(1j * (phi[:, None] + self.psi))[:, None, :]        # (M, 1, n_j)
        z = (R[:, None, None] * et + rho * ej) - self.ei              # (M, n_i, n_j)
        alpha = np.angle(z * self.turn_i)       # from the sensor's direction to r_ij
        # from j-hat to -r_ij: the same direction turned by sdir_i + pi - (phi + psi_j), wrapped
        # (one arctan2 for both angles)
        beta = alpha + (self.sdir + np.pi - (phi[:, None] + self.edir)[:, None, :])
        beta -= _TWO_PI * np.rint(beta * (1.0 / _TWO_PI))
        r = np.abs(z)
        S, dS = self._sensor(alpha)
        E, dE = self._emitter(beta)
        A, dA = self._amplitude(r, power)
        SE = S * E
        lam = (SE * A).reshape(M, n * n)
        if self.gain is not None and gain:
            lam = lam * self.gain
        if not jacobian:
            return lam
        with np.errstate(divide="ignore", invalid="ignore"):
            w = 1.0 / z
        b_ = S * dE * A                # d lambda / d beta
        ab = dS * E * A + b_           # d lambda / d alpha + d lambda / d beta
        c2 = SE * dA * r               # d lambda / d r, times r
        # R: dz = e^{i theta}; theta: dz = i R e^{i theta}
        u = et * w
        dR = ab * u.imag + c2 * u.real
        dT = R[:, None, None] * (ab * u.real - c2 * u.imag)
        # phi: dz = i rho e^{i(phi + psi_j)}, and beta turns with -phi
        u = ej * w
        dP = rho * (ab * u.real - c2 * u.imag) - b_
        out = [d.reshape(M, n * n) for d in (dR, dT, dP)]
        if self.gain is not None and gain:
            out = [d * self.gain for d in out]
        return lam, out


_TWO_PI = 2.0 * np.pi


def _turn_permutations(psi: np.ndarray):
    """perm (n, n) with psi_j + 2 pi k / n = psi_perm[k, j] (mod 2 pi), or None when the
    channel directions psi (rad) are not evenly spaced."""
    n = psi.size
    turned = psi[None, :] + 2 * np.pi * np.arange(n)[:, None] / n            # (k, j)
    gap = wrap_angle(turned[:, :, None] - psi[None, None, :])                # (k, j, j')
    hit = np.abs(gap) < 1e-9
    if not np.all(hit.sum(axis=-1) == 1):
        return None
    return np.argmax(hit, axis=-1)


def brightness_and_jacobian(models, R, theta, phi, power=255):
    """Eq. 4 and its Jacobian for poses of any (broadcast) shape.

    Returns lambda (..., n, n) in counts and J (..., n, n, 3) with J[..., 0] = d lambda / dR
    (counts/cm), J[..., 1] = d lambda / d theta and J[..., 2] = d lambda / d phi (counts/rad).
    """
    R, theta, phi = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (R, theta, phi)))
    shape = R.shape
    n = models.platform.n
    pw = np.broadcast_to(np.asarray(power), shape).reshape(-1)
    fwd = PoseJacobian(models)
    lam, d = fwd.evaluate(R.reshape(-1), theta.reshape(-1), phi.reshape(-1), pw)
    J = np.stack(d, axis=-1)
    return lam.reshape(shape + (n, n)), J.reshape(shape + (n, n, 3))
