"""Serial fault injection: the pure layer, the rig, and what a host sees on ptys / sim://."""

import os
import time
from types import SimpleNamespace

import numpy as np
import pytest
import serial

from firmware_sim import start_emulator
from firmware_sim.emulator import Rig
from firmware_sim.faults import SerialFaults, parse_fault_overrides
from firmware_sim.world import WorldError

serial.protocol_handler_packages.append("firmware_sim")


def spec(**kw):
    base = dict(serial_drop=0.0, serial_corrupt=0.0, reply_delay_prob=0.0, reply_delay_s=0.0,
                reply_loss=0.0, port_vanish=0.0, port_return_s=1.0)
    base.update(kw)
    return SimpleNamespace(**base)


def binomial_ok(k, n, p, z=5.0):
    return abs(k - n * p) <= z * np.sqrt(n * p * (1 - p)) + 1


def test_corruption_flips_one_bit_at_the_configured_rate():
    f = SerialFaults(spec(serial_corrupt=0.01), np.random.default_rng(1))
    data = bytes(range(256)) * 400
    f.outbound(data, 0.0)
    out = f.release(0.0)
    assert len(out) == len(data)
    a, b = np.frombuffer(data, np.uint8), np.frombuffer(out, np.uint8)
    diff = a ^ b
    assert binomial_ok(int((diff != 0).sum()), a.size, 0.01)
    assert set(np.unique(diff[diff != 0])) <= {1, 2, 4, 8, 16, 32, 64, 128}


def test_drop_rate_both_directions():
    f = SerialFaults(spec(serial_drop=0.05), np.random.default_rng(2))
    data = b"x" * 40000
    inbound, vanish = f.inbound(data)
    assert not vanish and binomial_ok(len(data) - len(inbound), len(data), 0.05)
    f.outbound(data, 0.0)
    assert binomial_ok(len(data) - len(f.release(0.0)), len(data), 0.05)


def test_reply_loss_drops_whole_lines():
    f = SerialFaults(spec(reply_loss=0.3), np.random.default_rng(3))
    lines = [b"line %04d\r\n" % i for i in range(2000)]
    f.outbound(b"".join(lines), 0.0)
    got = f.release(0.0).split(b"\r\n")[:-1]
    assert set(got) <= {l[:-2] for l in lines}
    assert binomial_ok(2000 - len(got), 2000, 0.3)
    assert got == sorted(got)                              # order kept


def test_reply_delay_holds_the_line_and_what_follows():
    f = SerialFaults(spec(reply_delay_prob=1.0, reply_delay_s=2.0), np.random.default_rng(4))
    f.outbound(b"ok\r\n", 1.0)
    f.outbound(b"par", 1.5)                                 # partial line: waits for its newline
    assert f.release(2.9) == b"" and f.next_release(2.9) == pytest.approx(0.1)
    assert f.release(3.0) == b"ok\r\n"
    f.outbound(b"tial\r\n", 3.0)
    assert f.release(4.9) == b"" and f.release(5.0) == b"partial\r\n"


def test_port_vanish_after_a_command_line():
    f = SerialFaults(spec(port_vanish=1.0, port_return_s=-1.0), np.random.default_rng(5))
    assert f.return_s is None
    assert f.inbound(b"$I\nG0 X-1\n") == (b"$I\n", True)   # the line arrives, the rest is lost
    assert f.inbound(b"partial") == (b"partial", False)


def test_fault_overrides_parse_and_validate():
    assert parse_fault_overrides(["droplet.serial_corrupt=1e-3", "gantry.limit_hit=0.5"]) == {
        "faults.droplet.serial_corrupt": 1e-3, "faults.gantry.limit_hit": 0.5}
    for bad in ("droplet.limit_hit=1", "camera.serial_drop=0", "gantry.serial_drop", "gantry.serial_drop=x"):
        with pytest.raises(ValueError):
            parse_fault_overrides([bad])
    with pytest.raises(WorldError):
        Rig(seed=1, faults=["droplet.serial_drop=2"])       # ranges are the world's


def test_rig_missed_steps_show_in_enc():
    rig = Rig(seed=7, faults=["gantry.missed_steps=1", "gantry.missed_steps_mm=1.5"])
    rig.read("gantry")
    rig.feed("gantry", b"$H\nG0 X-100\n")
    while rig.step():
        pass
    rig.read("gantry")
    rig.feed("gantry", b"?")
    rep = rig.read("gantry")
    assert b"MPos:-100.000," in rep and rep.endswith(b"|Enc:-98.500>\r\n")
    assert rig.pose()[0] == pytest.approx(31.0 - 9.85)    # truth follows the carriage


def test_sim_reply_loss_and_vanish():
    url = "sim://gantry?rig=faults-a&seed=1&fault=reply_loss=1"
    g = serial.serial_for_url(url, timeout=0.3)
    assert g.read(100) == b""                               # even the banner is lost
    g.write(b"$I\n")
    assert g.read(100) == b""
    d = serial.serial_for_url("sim://droplet?rig=faults-b&seed=1"
                              "&fault=port_vanish=1&fault=port_return_s=0.3", timeout=1)
    d.write(b"get_id\n")
    with pytest.raises(serial.SerialException):
        d.read(10)
    d.close()
    with pytest.raises(serial.SerialException):
        serial.serial_for_url("sim://droplet?rig=faults-b", timeout=1)
    time.sleep(0.35)
    d = serial.serial_for_url("sim://droplet?rig=faults-b", timeout=1)
    assert d.is_open


# --- over real ptys -------------------------------------------------------

def _wait_path(path, present, timeout=10.0):
    end = time.monotonic() + timeout
    while os.path.exists(path) != present:
        assert time.monotonic() < end, f"{path} exists={not present} after {timeout} s"
        time.sleep(0.02)


def test_pty_corrupted_bytes_at_roughly_the_rate():
    p = 0.01
    with start_emulator(seed=11, faults={"gantry.serial_corrupt": p}) as h:
        g = serial.Serial(h.gantry_port, 115200, timeout=3)
        rig = Rig(seed=11)                                  # clean reference for the dump
        rig.feed("gantry", b"$$\n")
        rig.read("gantry")
        expected = Rig(seed=11)
        expected.read("gantry")
        expected.feed("gantry", b"$$\n")
        ref = expected.read("gantry")
        time.sleep(0.3)
        g.reset_input_buffer()
        flips = total = 0
        for _ in range(12):
            g.write(b"$$\n")
            got = g.read(len(ref))
            time.sleep(0.05)
            g.reset_input_buffer()
            if len(got) == len(ref):
                diff = np.frombuffer(got, np.uint8) ^ np.frombuffer(ref, np.uint8)
                flips += int((diff != 0).sum())
                total += len(ref)
        assert total >= 6 * len(ref)
        assert 0.3 * p * total <= flips <= 2.5 * p * total


def test_pty_dropped_reply():
    with start_emulator(seed=1, faults={"gantry.reply_loss": 1.0}) as h:
        g = serial.Serial(h.gantry_port, 115200, timeout=0.5)
        g.write(b"$I\n")
        assert g.read(200) == b""
    with start_emulator(seed=1) as h:
        g = serial.Serial(h.gantry_port, 115200, timeout=3)
        g.read_until(b"unlock]\r\n")                     # opening reset it: wait for the banner
        g.write(b"$I\n")
        assert g.read_until(b"ok\r\n").endswith(b"[OPT:V,15,128]\r\nok\r\n")


def test_pty_delayed_reply_in_realtime():
    with start_emulator(seed=1, realtime=True,
                        faults={"gantry.reply_delay_prob": 1.0, "gantry.reply_delay_s": 0.6}) as h:
        g = serial.Serial(h.gantry_port, 115200, timeout=5)
        time.sleep(1.0)                                     # let the delayed banner pass
        g.reset_input_buffer()
        t0 = time.monotonic()
        g.write(b"$I\n")
        line = g.readline()
        assert line.startswith(b"[VER:") and time.monotonic() - t0 >= 0.5


def test_pty_port_vanishes_and_returns():
    with start_emulator(seed=2, faults={"gantry.port_vanish": 1.0, "gantry.port_return_s": 0.5}) as h:
        g = serial.Serial(h.gantry_port, 115200, timeout=5)
        assert g.read_until(b"unlock]\r\n").endswith(b"[MSG:'$H'|'$X' to unlock]\r\n")
        g.write(b"$X\n")                                    # received, then the port goes away
        with pytest.raises(serial.SerialException):
            for _ in range(50):
                g.read(1)
                g.write(b"?")
        g.close()
        _wait_path(h.gantry_port, True)
        g = serial.Serial(h.gantry_port, 115200, timeout=5)  # same path, new pty
        out = g.read_until(b"unlock]\r\n")                   # GRBL reset: banner + Alarm
        assert b"Grbl 1.1h" in out and out.endswith(b"[MSG:'$H'|'$X' to unlock]\r\n")
        g.write(b"?")
        assert g.readline().startswith(b"<Alarm|")


# --- keyed draws: the faults a byte meets depend on what it is --------------

def test_faults_do_not_depend_on_how_the_stream_is_cut():
    data = b"".join(b"line %04d of the device, some text to corrupt\r\n" % i for i in range(300))
    cuts = np.sort(np.random.default_rng(9).choice(len(data), 120, replace=False))
    outs, ins = [], []
    for pieces in ([data], np.split(np.frombuffer(data, np.uint8), cuts)):
        f = SerialFaults(spec(serial_corrupt=0.01, serial_drop=0.01, reply_loss=0.05),
                         np.random.default_rng(12))
        got = b""
        for p in pieces:
            f.outbound(bytes(p), 0.0)
            got += f.release(0.0)
        outs.append(got)
        ins.append(b"".join(f.inbound(bytes(p))[0] for p in pieces))
    assert outs[0] == outs[1] and ins[0] == ins[1]
    assert outs[0] != data and ins[0] != data                     # faults were met


def test_the_same_line_in_another_context_meets_other_faults():
    ctx = [(1,)]
    f = SerialFaults(spec(serial_corrupt=0.05), np.random.default_rng(3), lambda: ctx[0])
    line = b"x" * 400 + b"\n"
    first = f.inbound(line)[0]
    ctx[0] = (2,)
    other = f.inbound(line)[0]
    ctx[0] = (1,)
    again = f.inbound(line)[0]        # context 1's second line: not a replay of its first
    assert len({first, other, again}) == 3
    g = SerialFaults(spec(serial_corrupt=0.05), np.random.default_rng(3), lambda: (1,))
    assert g.inbound(line)[0] == first                    # a restarted device: the same faults


PAPER_IDEAL = os.path.join(os.path.dirname(__file__), "..", "..", "data", "worlds",
                           "paper-ideal.toml")


def _settle(rig):
    while rig.step():
        pass


def _requests_at(rig, x_mm, n=12):
    """Move to X, then send n measurement requests one at a time: what the host reads."""
    rig.feed("gantry", b"G0 X%.3f\n" % x_mm)
    _settle(rig)
    rig.read("gantry")
    got = []
    for _ in range(n):
        rig.feed("droplet", b"rnb_c 255\n")
        _settle(rig)
        got.append(rig.read("droplet"))
    return got


def test_a_restarted_rig_meets_the_same_faults_at_the_same_point():
    """The resume case: a rig that went elsewhere first and a fresh one that comes straight
    to the point read the same bytes there (noise and serial faults alike)."""
    faults = ["droplet.serial_corrupt=0.01", "droplet.serial_drop=0.005",
              "gantry.serial_corrupt=0.01"]
    rigs = []
    for visits in ((-40.0, -100.0), (-100.0,)):
        rig = Rig(world=PAPER_IDEAL, seed=3, faults=faults)
        _settle(rig)
        rig.read("droplet")
        rig.feed("gantry", b"$H\n")
        _settle(rig)
        rig.read("gantry")
        rigs.append([_requests_at(rig, x) for x in visits][-1])
    uninterrupted, resumed = rigs
    assert uninterrupted == resumed
    clean = Rig(world=PAPER_IDEAL, seed=3)
    _settle(clean)
    clean.feed("gantry", b"$H\n")
    _settle(clean)
    assert _requests_at(clean, -100.0) != resumed          # the faults were met
