"""The host against the 264557f console: recorded exchanges in the shape of the real source
(cu-droplet 264557f), as (sent, reply) pairs through the real host code, and sweeps against
the emulated exact console with its diagnostics and with dropped bytes."""

from __future__ import annotations

import contextlib
import logging
import re
import time

import numpy as np
import pytest

import firmware_sim
from rig import load_run
from rig.testing import FakePort
from rig.config import RigConfig, Timeouts
from rig.droplet import COMMAND_GAP_S, GIVE_UP_S, MEASURE_TIMEOUT_S, NOT_OK, CommandRefused, DropletClient, EchoMismatch, RnbFailed
from rig.result_line import ParseError, RnbResult, format_result_line
from rig.serial_devices import SerialDroplet
from rig.session import run_sweep
from lab.rigs import run_emulated
from rig.link import Link
from rig.plans import make_plan
from rig.runstore import INTENSITY_COLUMNS, read_start, read_stop

UNKNOWN = b"\r\n\tCommand ( %s ) not recognized.\r\n"
L0 = np.arange(36).reshape(6, 6) * 4 + 11          # L[sensor, emitter]


def line(L=L0, r=14.25):
    """A 264557f result line: ID-> 0, bearing/heading the firmware's own from L."""
    return format_result_line(np.asarray(L), r, None, None, 0)


@contextlib.contextmanager
def console(pairs, **kw):
    port = FakePort(pairs)
    client = DropletClient(Link("fake", opener=lambda spec: port, name="droplet"), **kw)
    yield client, port
    assert not port.pairs, f"never exchanged: {port.pairs}"


def test_timeouts_come_from_the_real_timing():
    assert 7.1 < GIVE_UP_S < 7.3
    assert MEASURE_TIMEOUT_S >= GIVE_UP_S + 2                 # a real margin over "Gave up"
    assert RigConfig().timeouts.measure_s >= GIVE_UP_S + 2
    assert COMMAND_GAP_S > 5 / 1024


def test_start_on_264557f_has_no_get_id_and_paces_its_probes():
    pairs = [(b"get_id\n", b"get_id" + UNKNOWN % b"get_id"),
             (b"rnb_ck 1\n", b"rnb_ck 1" + UNKNOWN % b"rnb_ck"),
             (b"sim_clock\n", b"sim_clock" + UNKNOWN % b"sim_clock")]
    port = FakePort(pairs)
    dev = SerialDroplet(Link("fake", opener=lambda spec: port, name="droplet"), RigConfig())
    assert dev.start() == {"id": None, "checksum": False, "clock": False}
    gaps = np.diff(port.times)
    assert (gaps >= COMMAND_GAP_S - 1e-3).all(), gaps      # none within 5 ticks of the last
    assert dev.client.paced


def test_unknown_rnb_n_then_a_paced_rnb_c():
    pairs = [(b"rnb_n 2 255\n", b"rnb_n 2 255" + UNKNOWN % b"rnb_n"),
             (b"rnb_c 255\n", b"rnb_c 255\r\n" + line() + b"\r\n"),
             (b"rnb_c 255\n", b"rnb_c 255\r\n" + line(L0 + 1) + b"\r\n")]
    port = FakePort(pairs)
    dev = SerialDroplet(Link("fake", opener=lambda spec: port, name="droplet"), RigConfig())
    out = dev.measure(2, 255)
    assert [type(o) for o in out] == [RnbResult, RnbResult] and dev.client.has_batch is False
    assert port.times[1] - port.times[0] >= COMMAND_GAP_S - 1e-3    # the fallback waited
    assert port.times[2] - port.times[1] < COMMAND_GAP_S             # a result proves the time


def test_diagnostics_are_skipped_counted_and_logged(caplog):
    reply = (b"rnb_c 250\r\n#ERR2#ERROR: alpha out of range (alpha: 1.723000, sensor 3)\r\n"
             b"ERROR: beta out of range (beta: -2.010000, emitter 0)\r\nIR fixed busy !!! (probably bad)\r\n"
             b"foo\r\n#ERR1##ERR3#" + line() + b"\r\n")
    with caplog.at_level(logging.INFO, logger="rig.droplet"), console([(b"rnb_c 250\n", reply)]) as (d, _):
        res = d.measure(250)
    np.testing.assert_array_equal(res.L, L0)
    assert res.tx_id == 0
    assert d.diagnostics == {"IR error": 3, "alpha out of range": 1, "beta out of range": 1,
                             "IR busy": 1, "unrecognised line": 1}
    assert sum("skipped" in r.getMessage() for r in caplog.records) == 7
    assert all(r.name == "rig.droplet" for r in caplog.records)


def test_unexpected_power_lines_then_the_result():
    reply = b"rnb_c 100\r\n" + b"ERROR: Unexpected power: 100\r\n" * 9 + line() + b"\r\n"
    with console([(b"rnb_c 100\n", reply)]) as (d, _):
        assert isinstance(d.measure(100), RnbResult)
    assert d.diagnostics["unexpected power"] == 9


def test_not_ok_to_send_has_no_line_end_and_glues_to_the_next_echo():
    pairs = [(b"rnb_c 255\n", b"rnb_c 255\r\nIR busy: 4 TX\r\n" + NOT_OK.encode()),
             (b"rnb_c 255\n", b"rnb_c 255\r\n" + line() + b"\r\n")]
    with console(pairs) as (d, _):
        t0 = time.monotonic()
        with pytest.raises(RnbFailed, match="Not ok to send"):
            d.measure(255)
        assert time.monotonic() - t0 < 0.5                   # not the measurement timeout
        np.testing.assert_array_equal(d.measure(255).L, L0)   # "...send.rnb_c 255" is the echo


def test_a_garbled_echo_discards_the_measurement_then_the_next_is_clean():
    pairs = [(b"rnb_c 255\n", b"rnb_c 25\r\n" + line(L0 + 2) + b"\r\n"),     # ran at power 25
             (b"rnb_c 255\n", b"rnb_c 255\r\n" + line() + b"\r\n")]
    with console(pairs) as (d, _):
        with pytest.raises(EchoMismatch):
            d.measure(255)
        np.testing.assert_array_equal(d.measure(255).L, L0)
    assert d.diagnostics["echo mismatch"] == 1


def test_a_refusal_after_a_garbled_echo_is_a_retryable_fault():
    # the extended console refuses a power it has no table for; a dropped digit made it ask
    pairs = [(b"rnb_c 255\n", b"rnb_c 25\r\nERROR: no amplitude table for power 25\r\n")]
    with console(pairs) as (d, _):
        with pytest.raises(EchoMismatch):
            d.measure(255)
    pairs = [(b"rnb_c 25\n", b"rnb_c 25\r\nERROR: no amplitude table for power 25\r\n")]
    with console(pairs) as (d, _):
        with pytest.raises(CommandRefused):                  # asked for it: a real refusal
            d.measure(25)


def test_a_corrupted_matrix_digit_is_caught_by_the_printed_angles():
    good = line()
    bad = good.replace(b"{11,", b"{17,", 1)
    assert bad != good
    with console([(b"rnb_c 255\n", b"rnb_c 255\r\n" + bad + b"\r\n")]) as (d, _):
        with pytest.raises(ParseError, match="disagree"):
            d.measure(255)
        assert d.verify_estimate is None                     # still learning: nothing agreed yet
    pairs = [(b"rnb_c 255\n", b"rnb_c 255\r\n" + line(L0 + k) + b"\r\n") for k in range(3)]
    with console(pairs) as (d, _):
        for _ in range(3):
            d.measure(255)
        assert d.verify_estimate is True


def test_a_foreign_estimator_turns_the_check_off_after_learning():
    lines = [format_result_line(L0 + k, 10.0, 1.0, 2.0, 0) for k in range(10)]
    pairs = [(b"rnb_c 255\n", b"rnb_c 255\r\n" + x + b"\r\n") for x in lines]
    with console(pairs) as (d, _):
        outcomes = []
        for _ in range(10):
            try:
                outcomes.append(d.measure(255))
            except ParseError as exc:
                outcomes.append(exc)
    assert all(isinstance(o, ParseError) for o in outcomes[:9])
    assert isinstance(outcomes[9], RnbResult) and d.verify_estimate is False


# -- sweeps against the emulated exact console ------------------------------------------------

GLUED = re.compile(rb"^(?:#ERR[123]#|ERROR: RNB request failed\. Not ok to send\.)+")


def sent_matrices(tap) -> list[tuple[int, ...]]:
    from rig.result_line import parse_result_line
    out = []
    for raw in re.split(rb"[\r\n]+", (tap / "droplet.tap").read_bytes()):
        raw = GLUED.sub(b"", raw)
        if raw.startswith(b"{Range"):
            out.append(tuple(parse_result_line(raw).L.reshape(-1).tolist()))
    return out


def accepted(df) -> list[tuple[int, ...]]:
    ok = df[df.status == "ok"].sort_values(["t_wall_s", "point", "repeat"], kind="stable")
    return [tuple(r) for r in ok[INTENSITY_COLUMNS].to_numpy().tolist()]


def noisy_world(tmp_path):
    w = tmp_path / "world.toml"
    w.write_text("[droplet]\nfirmware = \"264557f\"\nir_glitch = 0.3\ntx_busy = 0.05\n"
                 "rx_stuck = 0.05\nstray_message = 0.2\n")
    return w


@pytest.mark.slow
def test_sweep_with_diagnostics_loses_no_printed_matrix(tmp_path):
    plan = make_plan("grid", grid={"range_cm": [9.0, 14.0, 22.0], "theta_deg": [-40.0, 0.0, 75.0],
                                   "phi_deg": [180.0]}, repeats=6)
    tap = tmp_path / "tap"
    with firmware_sim.start_emulator(seed=5, world=noisy_world(tmp_path), tap=tap) as emu:
        res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", seed=5,
                        handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    assert sorted(zip(df.point, df["repeat"])) == sorted((p.index, r) for p in plan for r in range(6))
    raw = (tap / "droplet.tap").read_bytes()                   # the diagnostics really happened
    assert re.search(rb"#ERR[123]#\{Range", raw) and NOT_OK.encode() + b"rnb_c" in raw
    assert b"\r\nfoo\r\n{Range" in raw and b"IR fixed busy" in raw
    assert accepted(df) == sent_matrices(tap)                  # every printed matrix, no other
    assert read_start(tmp_path / "run")["devices"]["droplet"]["id"] is None
    assert (df[df.status == "ok"].fw_id == 0).all()
    assert read_stop(tmp_path / "run")["timeouts"] == 0         # no command dropped (5-tick rule)


@pytest.mark.slow
def test_sweep_with_dropped_bytes_stores_only_printed_matrices(tmp_path):
    plan = make_plan("grid", grid={"range_cm": [10.0, 16.0], "theta_deg": [-60.0, 0.0, 60.0],
                                   "phi_deg": [180.0]}, repeats=15)
    tap = tmp_path / "tap"
    cfg = RigConfig(timeouts=Timeouts(measure_s=MEASURE_TIMEOUT_S))
    with firmware_sim.start_emulator(seed=9, world=noisy_world(tmp_path), tap=tap,
                                     faults={"droplet.serial_drop": 2e-3,
                                             "droplet.serial_corrupt": 1e-3}) as emu:
        res = run_sweep(plan, emu.gantry_port, emu.droplet_port, tmp_path / "run", seed=9,
                        config=cfg, handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    assert sorted(zip(df.point, df["repeat"])) == sorted((p.index, r) for p in plan for r in range(15))
    acc, sent = accepted(df), sent_matrices(tap)
    it = iter(sent)
    assert all(any(a == s for s in it) for a in acc), "an accepted matrix was never printed"
    stop = read_stop(tmp_path / "run")
    assert stop["rejected_lines"] > 0 and (df.status == "ok").mean() > 0.9


def test_run_emulated_on_the_default_world_uses_the_exact_console(tmp_path):
    plan = make_plan("grid", grid={"range_cm": [12.0, 18.0], "theta_deg": [0.0], "phi_deg": [180.0]},
                     repeats=3)
    res = run_emulated(plan, tmp_path / "run", seed=3, handle_sigint=False)
    assert res.status == "complete"
    df = load_run(tmp_path / "run")
    assert (df.status == "ok").all() and (df.power == 255).all()
    # 264557f has no sim_clock: the time is the emulated rig's clock, >= 0.75 s a matrix
    t = df.sort_values("t_wall_s").t_virtual_s.to_numpy()
    assert (t[3:] - t[:3] >= 3 * 0.75).all()
    dev = read_start(tmp_path / "run")["devices"]["droplet"]
    assert (dev["id"], dev["checksum"], dev["clock"]) == (None, False, False)
    # the probes (get_id, rnb_ck, sim_clock, rnb_n) and the rnb_c after them were paced: the
    # console dropped none (a dropped rnb_c would have cost a measurement timeout)
    assert read_stop(tmp_path / "run")["timeouts"] == 0
