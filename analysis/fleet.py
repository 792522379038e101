"""A fleet file (fleet.json): the shared shapes and each robot's own factors, and the models of a
pair of robots for estimation.

Format (``format`` 1): ``shapes`` is a models file (``analysis.models.ModelSet.to_dict``) without
per-unit factors; ``reference`` the calibrated pair's ids ``{"rx": A, "tx": B}``; ``robots`` maps
each robot id (a decimal string) to its factors: ``sensor_gain``, ``sensor_offset_deg``,
``emitter_gain``, ``emitter_skew_deg`` (n numbers each) with their standard errors
(``*_se``, ``*_se_deg``) and ``rig_time_s``; ``median`` the fleet's median factors, what a robot
the file does not list gets (``pair_models`` flags it).

The estimators take a ``ModelSet``; ``pair_models`` puts RX's sensor gains and offsets and TX's
emitter gains into the shared shapes. The ModelSet has no emitter skews, so a robot's emitter
skews are recorded here but not used by the estimators.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.errors import InputError
from analysis.models import ModelSet

FACTOR_KEYS = ("sensor_gain", "sensor_offset_deg", "emitter_gain", "emitter_skew_deg")
#: Unknown-robot flags of ``pair_models`` / ``factor_rows``.
UNKNOWN_RX, UNKNOWN_TX = 1, 2


def _robot_entry(sensor: dict, emitter: dict, rig_time_s: float | None) -> dict:
    return {"sensor_gain": sensor["gain"], "sensor_gain_se": sensor.get("gain_se"),
            "sensor_offset_deg": sensor["offset_deg"],
            "sensor_offset_se_deg": sensor.get("offset_se_deg"),
            "emitter_gain": emitter["gain"], "emitter_gain_se": emitter.get("gain_se"),
            "emitter_skew_deg": emitter["offset_deg"],
            "emitter_skew_se_deg": emitter.get("offset_se_deg"), "rig_time_s": rig_time_s}


def fleet_document(models: ModelSet, journal: dict, n: int) -> dict:
    """fleet.json's content from the shared models and a fleet calibration's journal (its
    ``sides``: ``"<id>.sensor"`` / ``"<id>.emitter"`` -> gain, offset_deg and their se; and
    ``done``: id -> rig time)."""
    shapes = models.to_dict()
    shapes.pop("units", None)
    robots = {}
    sides = journal.get("sides", {})
    for rid, rig_s in sorted(journal.get("done", {}).items(), key=lambda kv: int(kv[0])):
        robots[str(rid)] = _robot_entry(sides[f"{rid}.sensor"], sides[f"{rid}.emitter"], rig_s)
    ref = journal.get("reference") or [None, None]
    ref_time = journal.get("phases", {}).get("reference", {}).get("rig_time_s")
    doc = {"format": 1, "kind": "droplet-fleet", "shapes": shapes,
           "reference_rig_time_s": ref_time,
           "reference": {"rx": ref[0], "tx": ref[1]}, "robots": robots}
    doc["median"] = {k: (np.median([r[k] for r in robots.values()], axis=0).tolist() if robots
                         else ([1.0] * n if k.endswith("gain") else [0.0] * n))
                     for k in FACTOR_KEYS}
    return doc


@dataclasses.dataclass
class Fleet:
    shapes: ModelSet
    robots: dict[int, dict]
    median: dict
    reference: dict

    @property
    def n(self) -> int:
        return self.shapes.platform.n

    def factors(self, robot) -> tuple[dict, bool]:
        """(factors, known) of a robot id (int, numeric string, or None/NaN: unknown)."""
        try:
            rid = int(robot)
        except (TypeError, ValueError):
            return self.median, False
        f = self.robots.get(rid)
        return (f, True) if f is not None else (self.median, False)

    def pair_models(self, rx, tx) -> tuple[ModelSet, int]:
        """The shared shapes with RX's sensor and TX's emitter factors, and a flag
        (``UNKNOWN_RX`` | ``UNKNOWN_TX`` for a robot the fleet does not list: median factors)."""
        fr, kr = self.factors(rx)
        ft, kt = self.factors(tx)
        m = dataclasses.replace(
            self.shapes, sensor_gain=np.asarray(fr["sensor_gain"], float),
            sensor_offset_rad=np.radians(np.asarray(fr["sensor_offset_deg"], float)),
            emitter_gain=np.asarray(ft["emitter_gain"], float),
            emitter_offset_rad=np.radians(np.asarray(ft["emitter_skew_deg"], float)))
        return m, (0 if kr else UNKNOWN_RX) | (0 if kt else UNKNOWN_TX)


def _vector(d: dict, key: str, n: int, where: str) -> list[float]:
    v = d.get(key)
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        a = np.array([])
    if a.shape != (n,) or not np.all(np.isfinite(a)) or (key.endswith("gain") and np.any(a <= 0)):
        raise InputError(f"{where}: {key} must be {n} finite numbers" +
                         (" > 0" if key.endswith("gain") else ""))
    return a.tolist()


def load_fleet(path: str | Path) -> Fleet:
    """Read and check a fleet file (InputError naming what is wrong)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"{p}: cannot read the fleet file ({exc.strerror or exc})") from None
    except ValueError:
        raise InputError(f"{p}: not JSON") from None
    if not isinstance(d, dict) or d.get("kind") != "droplet-fleet" or "shapes" not in d:
        raise InputError(f"{p}: not a fleet file (expected kind droplet-fleet with shapes)")
    shapes = ModelSet.from_dict(d["shapes"], f"{p}: shapes")
    n = shapes.platform.n
    robots = {}
    raw = d.get("robots")
    if not isinstance(raw, dict):
        raise InputError(f"{p}: robots must map robot ids to factors")
    for k, v in raw.items():
        try:
            rid = int(k)
        except ValueError:
            raise InputError(f"{p}: robot id {k!r} is not an integer") from None
        if not isinstance(v, dict):
            raise InputError(f"{p}: robots.{k} must be a table")
        robots[rid] = {**v, **{key: _vector(v, key, n, f"{p}: robots.{k}") for key in FACTOR_KEYS}}
    med = d.get("median") or {}
    median = {key: _vector(med, key, n, f"{p}: median") for key in FACTOR_KEYS}
    return Fleet(shapes, robots, median, d.get("reference") or {})


def robot_column(frame: pd.DataFrame, name: str) -> np.ndarray:
    """A table's ``rx_robot`` / ``tx_robot`` column (InputError if absent), as objects."""
    if name not in frame.columns:
        raise InputError(f"--fleet needs a {name} column (which robot was RX / TX in each row)")
    return frame[name].to_numpy(object)


def pair_groups(frame: pd.DataFrame):
    """(rx, tx, row indices) of each robot pair in the table (missing ids as None)."""
    rx = robot_column(frame, "rx_robot")
    tx = robot_column(frame, "tx_robot")

    def key(v):
        try:
            return int(v)
        except (TypeError, ValueError):
            return None
    keys = [(key(a), key(b)) for a, b in zip(rx, tx)]
    groups: dict = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    return [(a, b, np.asarray(idx)) for (a, b), idx in groups.items()]


# -- estimation with each row's robots -------------------------------------------------------

FLEET_FLAG_NAMES = {0: "ok", UNKNOWN_RX: "unknown_rx", UNKNOWN_TX: "unknown_tx",
                    UNKNOWN_RX | UNKNOWN_TX: "unknown_rx_tx"}


def _power_of(power, idx):
    p = np.asarray(power)
    return p if p.ndim == 0 else p[idx]


def fleet_estimate(fleet: Fleet, frame: pd.DataFrame, L: np.ndarray, power, estimator,
                   **options):
    """``estimator(L, models, power=...)`` pair by pair (RX's sensor and TX's emitter factors
    for each row's ``rx_robot`` / ``tx_robot``): the Estimate of every row and the per-row
    fleet flag (0, or ``UNKNOWN_RX`` | ``UNKNOWN_TX`` where the median factors stood in)."""
    from analysis.estimators.common import Estimate
    N = len(L)
    cols = {"range_cm": np.full(N, np.nan), "bearing": np.full(N, np.nan),
            "heading": np.full(N, np.nan), "pair_sensor": np.full(N, -1, int),
            "pair_emitter": np.full(N, -1, int), "flag": np.zeros(N, int)}
    fflag = np.zeros(N, int)
    for rx, tx, idx in pair_groups(frame):
        models, flag = fleet.pair_models(rx, tx)
        est = estimator(L[idx], models, power=_power_of(power, idx), **options)
        for k in cols:
            cols[k][idx] = np.asarray(getattr(est, k))
        fflag[idx] = flag
    return Estimate(**cols), fflag


def fleet_bound(fleet: Fleet, frame: pd.DataFrame, R, theta, phi, power):
    """The Cramer-Rao bound at each row's pose under its pair's factors (``analysis.crlb``)."""
    from analysis.crlb import CRLB, bound
    N = len(frame)
    out = {k: np.full(N, np.nan) for k in ("range_cm", "bearing", "heading")}
    R, theta, phi = (np.broadcast_to(np.asarray(v, float), (N,)) for v in (R, theta, phi))
    for rx, tx, idx in pair_groups(frame):
        models, _ = fleet.pair_models(rx, tx)
        b = bound(models, R[idx], theta[idx], phi[idx], _power_of(power, idx))
        for k in out:
            out[k][idx] = np.asarray(getattr(b, k))
    return CRLB(**out)


def models_and_fleet(models_path, fleet_path) -> tuple[ModelSet, Fleet | None]:
    """The models a command estimates or predicts with: the fleet's shapes with ``--fleet``
    (which then holds them: a ``--models`` beside it is an InputError), else ``--models``'s
    file (None: the published constants)."""
    if fleet_path is None:
        return ModelSet.load(models_path), None
    if models_path is not None:
        raise InputError("--fleet holds the shapes: leave out --models")
    fleet = load_fleet(fleet_path)
    return fleet.shapes, fleet
