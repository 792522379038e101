"""Fuzzing the protocol parsers, the emulators' feed() and the estimators' input with
hypothesis: no crash, no hang (each example is bounded in wall time), and a corrupted line
never parses as a result when checksums are on. A few hundred examples each in the suite;
the ``long`` variants (``pytest -m long`` or DROPLET_LONG=1) run 10,000 each."""

from __future__ import annotations

import contextlib
import signal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from analysis.estimators import ESTIMATORS, FLAG_NAMES
from analysis.models import ModelSet
from firmware_sim.emulator import Rig
from rig.droplet import ParseError, RnbResult, format_result_line, parse_result_line
from rig.gantry import GrblProtocolError, Status, parse_status

EXAMPLE_S = 5.0    # wall seconds one example may take before it counts as a hang
SUITE, LONG = 300, 10_000


def fuzz(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Hang(Exception):
    pass


@contextlib.contextmanager
def bounded(seconds: float = EXAMPLE_S):
    """Fail an example that runs longer than `seconds` (SIGALRM; main thread only)."""
    def on_alarm(signum, frame):
        raise Hang(f"example ran over {seconds} s")
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


GOOD_L = np.arange(36).reshape(6, 6) * 5 % 180
GOOD = format_result_line(GOOD_L, 20.658935, -36.735115, 169.682601, 36717, checksum=True)


@st.composite
def mutated(draw, base: bytes):
    """`base` with a few byte flips, deletions and insertions."""
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "delete", "insert"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "delete" and data:
            del data[i]
        else:
            data.insert(i, draw(st.integers(0, 255)))
    return bytes(data)


LINES = st.one_of(st.binary(max_size=400), mutated(GOOD),
                  st.text(max_size=300).map(lambda s: s.encode("utf-8", "replace")))


def check_result_line(line: bytes) -> None:
    with bounded():
        for ck in (False, True):
            try:
                res = parse_result_line(line, checksum=ck)
            except ParseError:
                continue
            assert isinstance(res, RnbResult) and res.L.shape == (6, 6)
            assert ((0 <= res.L) & (res.L <= 255)).all()
            if ck:   # with checksums on, only the line as sent can parse
                assert line == GOOD


@fuzz(SUITE)
@given(LINES)
def test_fuzz_result_line_parser(line):
    check_result_line(line)


@pytest.mark.long
@fuzz(LONG)
@given(LINES)
def test_fuzz_result_line_parser_long(line):
    check_result_line(line)


STATUS = "<Run|MPos:-29.000,-43.200,-21.600|FS:1172,0|WCO:0.000,0.000,0.000|Enc:-29.000>"
STATUS_LINES = st.one_of(st.text(max_size=200), mutated(STATUS.encode()).map(
    lambda b: b.decode("ascii", "replace")))


def check_status(line: str) -> None:
    with bounded():
        try:
            st_ = parse_status(line)
        except GrblProtocolError:
            return
        assert isinstance(st_, Status) and len(st_.mpos) >= 3
        assert all(np.isfinite(st_.mpos))


@fuzz(SUITE)
@given(STATUS_LINES)
def test_fuzz_status_parser(line):
    check_status(line)


@pytest.mark.long
@fuzz(LONG)
@given(STATUS_LINES)
def test_fuzz_status_parser_long(line):
    check_status(line)


# -- the emulators' feed(): random bytes, then bounded virtual time ------------------------
_RIG = {}


def rig() -> Rig:
    if "r" not in _RIG:
        _RIG["r"] = Rig(None, seed=0)
    return _RIG["r"]


COMMANDS = [b"rnb_c\n", b"rnb_n 2 255\n", b"get_id\n", b"rnb_ck 1\n", b"$H\n", b"$X\n",
            b"G53 G0 X-10 Y-90 Z-90\n", b"?", b"!", b"~", b"\x18", b"$$\n", b"G4 P0.1\n",
            b"$J=G91 X-1 F100\n", b"\x85", b"$130=10\n", b"G1 X-5\n"]
FEEDS = st.lists(st.one_of(st.binary(max_size=64), st.sampled_from(COMMANDS)), max_size=12)


def check_feed(device: str, chunks: list[bytes]) -> None:
    r = rig()
    with bounded():
        for chunk in chunks:
            r.feed(device, chunk)
            r.advance(0.5)
            assert isinstance(r.read(device), bytes)
        steps = 0
        while r.next_event() is not None and steps < 200:   # let it finish what it started
            r.advance(min(r.next_event() + 1e-6, 30.0))
            r.read("gantry"), r.read("droplet")
            steps += 1


@fuzz(SUITE)
@given(st.sampled_from(["gantry", "droplet"]), FEEDS)
def test_fuzz_emulator_feed(device, chunks):
    check_feed(device, chunks)


@pytest.mark.long
@fuzz(LONG)
@given(st.sampled_from(["gantry", "droplet"]), FEEDS)
def test_fuzz_emulator_feed_long(device, chunks):
    check_feed(device, chunks)


# -- estimators: any matrix gives an estimate or a flag, never an exception -----------------
MODELS = ModelSet.published()
VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.integers(0, 255).map(float), st.floats(-1.0, 300.0))
MATRICES = st.lists(st.lists(VALUES, min_size=36, max_size=36), min_size=1, max_size=4)


def check_estimators(rows: list[list[float]], power: int, methods) -> None:
    L = np.array(rows, dtype=float).reshape(-1, 6, 6)
    with bounded(), np.errstate(all="ignore"):
        for name in methods:
            est = ESTIMATORS[name](L, MODELS, power=power)
            assert est.range_cm.shape == est.bearing.shape == est.flag.shape == (len(L),)
            assert set(np.unique(est.flag).tolist()) <= set(FLAG_NAMES)
            ok = est.flag == 0
            assert np.isfinite(est.range_cm[ok]).all() and np.isnan(est.range_cm[~ok]).all()
            assert (np.abs(est.bearing[ok]) <= np.pi + 1e-9).all()


FAST = [m for m in ESTIMATORS if m != "ml"]


@fuzz(SUITE)
@given(MATRICES, st.sampled_from([250, 255]))
def test_fuzz_estimators(rows, power):
    check_estimators(rows, power, FAST)


@fuzz(60)
@given(MATRICES, st.sampled_from([250, 255]))
def test_fuzz_ml_estimator(rows, power):
    check_estimators(rows, power, ["ml"])


@pytest.mark.long
@fuzz(LONG)
@given(MATRICES, st.sampled_from([250, 255]))
def test_fuzz_estimators_long(rows, power):
    check_estimators(rows, power, list(ESTIMATORS))
