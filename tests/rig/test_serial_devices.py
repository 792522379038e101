"""Driver tests in the expected-protocol style: every byte the drivers write is pinned.

`expected_protocol(cls, pairs)` builds the driver on a fake port fed with
(sent bytes, reply bytes) pairs; a write that does not match the next expected
bytes fails at once, and leaving the block with pairs unused fails too.
"""

from __future__ import annotations


import numpy as np
import pytest
import serial

from analysis.errors import InputError
from rig.testing import FakePort, expected_protocol
from rig.droplet import DropletClient, RnbFailed
from rig.result_line import firmware_angles_deg, ParseError, RnbResult, format_result_line
from rig.gantry import GrblAlarm, GrblClient, GrblError, GrblProtocolError, parse_status
from rig.link import Link, LinkLost, LinkTimeout, PortError, open_serial


def result_line(L, ck=False, r=12.5, b=None, h=None, tx=7):
    """A result line; bearing and heading (None) the 2013 firmware's from L, as it prints them."""
    return format_result_line(np.asarray(L), r, b, h, tx, checksum=ck)


L0 = np.arange(36).reshape(6, 6) * 5 + 3  # L[sensor, emitter], all distinct


# -- gantry ------------------------------------------------------------------------
def test_grbl_command_ok_and_error_code_named():
    with expected_protocol(GrblClient, [(b"$X\n", b"[MSG:Caution: Unlocked]\r\nok\r\n"),
                                        (b"G4 Q1\n", b"error:20\r\n")]) as g:
        g.unlock()
        assert g.messages == ["[MSG:Caution: Unlocked]"]
        with pytest.raises(GrblError) as exc:
            g.command("G4 Q1")
    assert exc.value.code == 20
    assert "error:20" in str(exc.value) and "Unsupported" in str(exc.value)


def test_grbl_move_is_g53_rapid_and_wait_idle_polls_until_at_target():
    pairs = [(b"G53 G0 X-10.000 Y-360.000 Z-150.300\n", b"ok\r\n"),
             (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|Enc:0.000>\r\n"),   # not started yet
             (b"?", b"<Run|MPos:-5.000,-200.000,-100.000|FS:600,0|Enc:-5.000>\r\n"),
             (b"?", b"<Idle|MPos:-10.000,-360.000,-150.300|FS:0,0|Ov:100,100,100|Enc:-10.012>\r\n"),
             # Idle at the target is confirmed by a second report (a digit could be garbled)
             (b"?", b"<Idle|MPos:-10.000,-360.000,-150.300|FS:0,0|Enc:-10.012>\r\n")]
    with expected_protocol(GrblClient, pairs, poll_s=0.0) as g:
        g.move_to(-10.0, -360.0, -150.3)
        st = g.wait_idle((-10.0, -360.0, -150.3), timeout=2.0)
    assert st.idle and st.mpos == (-10.0, -360.0, -150.3)
    assert st.enc_x_mm == pytest.approx(-10.012)


def test_grbl_alarm_line_and_alarm_state_raise():
    with expected_protocol(GrblClient, [(b"G53 G0 X-300.000 Y0.000 Z0.000\n", b"ALARM:2\r\n")]) as g:
        with pytest.raises(GrblAlarm) as exc:
            g.move_to(-300, 0, 0)
    assert exc.value.code == 2 and "travel" in str(exc.value)
    with expected_protocol(GrblClient, [(b"?", b"<Alarm|MPos:-1.000,0.000,0.000|FS:0,0>\r\n")],
                           poll_s=0.0) as g:
        with pytest.raises(GrblAlarm):
            g.wait_idle(timeout=1.0)


def test_grbl_soft_reset_waits_for_banner_and_home_unlock_settings():
    pairs = [(b"\x18", b"ALARM:3\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n"),
             (b"$H\n", b"ok\r\n"),
             (b"$$\n", b"$0=10\r\n$100=80.000\r\n$130=265.000\r\n$131=720.000\r\nok\r\n"),
             (b"$I\n", b"[VER:1.1h.20190830:]\r\n[OPT:V,16,128]\r\nok\r\n")]
    with expected_protocol(GrblClient, pairs) as g:
        assert g.soft_reset() == "Grbl 1.1h ['$' for help]"
        g.home(timeout=1.0)
        s = g.settings()
        info = g.build_info()
    assert s == {0: 10.0, 100: 80.0, 130: 265.0, 131: 720.0}
    assert info == "[VER:1.1h.20190830:] [OPT:V,16,128]"


def test_grbl_feed_hold_resume_are_single_bytes():
    with expected_protocol(GrblClient, [(b"!", b""), (b"~", b"")]) as g:
        g.feed_hold()
        g.resume()


def test_grbl_timeout_when_no_ok():
    with expected_protocol(GrblClient, [(b"G53 G0 X0.000 Y0.000 Z0.000\n", b"")],
                           line_timeout=0.05) as g:
        with pytest.raises(LinkTimeout):
            g.move_to(0, 0, 0)


def test_parse_status_variants():
    st = parse_status("<Hold:0|WPos:-1.000,-2.000,-3.000|Bf:15,128|FS:0,0|WCO:1.000,2.000,3.000>")
    assert st.state == "Hold" and st.substate == "0" and st.mpos == (0.0, 0.0, 0.0)
    assert st.enc_x_mm is None
    st = parse_status("<Idle|WPos:-1.000,-2.000,-3.000|FS:0,0>", wco=(1.0, 1.0, 1.0))
    assert st.mpos == (0.0, -1.0, -2.0)
    for bad in ["Idle|MPos:0,0,0", "<Idle|MPos:0,x,0>", "<Idle|FS:0,0>", "<|MPos:0,0,0>",
                "<Idle|MPos:0,0>", "<Idle|MPos:0,0,0|Enc:nan>", "<Idle|MPos0,0,0>"]:
        with pytest.raises(GrblProtocolError):
            parse_status(bad)


# -- droplet -----------------------------------------------------------------------
def test_droplet_get_id_consumes_echo():
    with expected_protocol(DropletClient, [(b"get_id\n", b"get_id\nMy ID is: 1A2B\r\n")]) as d:
        assert d.get_id() == 0x1A2B


def test_droplet_measure_transposes_into_sensor_emitter():
    line = result_line(L0)
    with expected_protocol(DropletClient, [(b"rnb_c 255\n", b"rnb_c 255\n" + line + b"\r\n")]) as d:
        res = d.measure(255)
    assert isinstance(res, RnbResult)
    np.testing.assert_array_equal(res.L, L0)
    # the wire carries [emitter][sensor]: the first printed row is emitter 0 over the sensors
    first_row = line.split(b"{{")[1].split(b"}")[0]
    assert [int(v) for v in first_row.split(b",")] == L0[:, 0].tolist()
    b, h = firmware_angles_deg(L0)
    assert (res.range_cm, res.tx_id) == (12.5, 7)
    assert (res.bearing_deg, res.heading_deg) == (float(f"{b:f}"), float(f"{h:f}"))


def test_droplet_error_lines():
    pairs = [(b"rnb_c 255\n", b"rnb_c 255\nERROR: Gave up hearing from other droplet.\r\n"),
             (b"rnb_c\n", b"rnb_c\nERROR: RNB request failed. Not ok to send.\r\n")]
    with expected_protocol(DropletClient, pairs) as d:
        with pytest.raises(RnbFailed, match="Gave up"):
            d.measure(255)
        with pytest.raises(RnbFailed, match="Not ok to send"):
            d.measure()


def test_droplet_checksum_mode_verifies_and_rejects():
    good = result_line(L0, ck=True)
    bad = bytearray(good)
    bad[good.index(b"->{{") + 4] ^= 0x01  # flip a digit of the matrix, keep the checksum
    err = b"ERROR: Gave up hearing from other droplet."
    pairs = [(b"rnb_ck 1\n", b"rnb_ck 1\nChecksum: on\r\n"),
             (b"rnb_c 255\n", b"rnb_c 255\n" + good + b"\r\n"),
             (b"rnb_c 255\n", b"rnb_c 255\n" + bytes(bad) + b"\r\n"),
             (b"rnb_c 255\n", b"rnb_c 255\n" + result_line(L0) + b"\r\n"),  # suffix missing
             (b"rnb_c 255\n", b"rnb_c 255\n" + err + b" *%08X\r\n" % __import__("zlib").crc32(err))]
    with expected_protocol(DropletClient, pairs) as d:
        d.resync = lambda: None
        assert d.enable_checksum() is True
        np.testing.assert_array_equal(d.measure(255).L, L0)
        with pytest.raises(ParseError, match="checksum mismatch"):
            d.measure(255)
        with pytest.raises(ParseError, match="missing checksum"):
            d.measure(255)
        with pytest.raises(RnbFailed):
            d.measure(255)


def test_droplet_without_checksum_or_clock_commands():
    pairs = [(b"rnb_ck 1\n", b"rnb_ck 1\n\tCommand ( rnb_ck 1 ) not recognized.\r\n"),
             (b"sim_clock\n", b"sim_clock\n\tCommand ( sim_clock ) not recognized.\r\n")]
    with expected_protocol(DropletClient, pairs) as d:
        assert d.enable_checksum() is False
        assert d.checksum is False
        assert d.clock() is None
        assert d.clock() is None  # not asked again: the pairs would run out


def test_droplet_clock_and_power_and_tx():
    pairs = [(b"sim_clock\n", b"sim_clock\nClock: 12.345 s\r\n"),
             (b"rnb_pw 250\n", b"rnb_pw 250\nTX power: 250\r\n"),
             (b"rnb_tx 00AB\n", b"rnb_tx 00AB\nTX ID: 00AB\r\n"),
             (b"ir_read\n", b"ir_read\nIR: 20 21 19 20 22 18\r\n")]
    with expected_protocol(DropletClient, pairs) as d:
        assert d.clock() == pytest.approx(12.345)
        assert d.set_power(250) == 250
        assert d.set_tx(0xAB) == 0xAB
        assert d.ir_read() == [20, 21, 19, 20, 22, 18]


def test_droplet_batch_yields_each_outcome_and_checks_summary():
    a, b = result_line(L0), result_line(L0 + 1)
    reply = (b"rnb_n 3 255\n" + a + b"\r\nERROR: Gave up hearing from other droplet.\r\n"
             + b + b"\r\nRNB done: 2/3\r\n")
    with expected_protocol(DropletClient, [(b"rnb_n 3 255\n", reply)]) as d:
        out = list(d.measure_batch(3, 255))
    assert isinstance(out[0], RnbResult) and isinstance(out[1], RnbFailed)
    np.testing.assert_array_equal(out[2].L, L0 + 1)
    reply = b"rnb_n 3\n" + a + b"\r\nRNB done: 1/3\r\n"
    with expected_protocol(DropletClient, [(b"rnb_n 3\n", reply)]) as d:
        got = []
        with pytest.raises(ParseError, match="batch ended"):
            for o in d.measure_batch(3):
                got.append(o)
    assert len(got) == 1


def test_droplet_batch_unknown_on_old_firmware():
    from rig.droplet import UnknownCommand
    with expected_protocol(DropletClient, [(b"rnb_n 2 255\n",
                                            b"rnb_n 2 255\n\tCommand ( rnb_n ) not recognized.\r\n")]) as d:
        with pytest.raises(UnknownCommand):
            list(d.measure_batch(2, 255))
        assert d.has_batch is False


def test_droplet_missing_echo_is_tolerated():
    with expected_protocol(DropletClient, [(b"get_id\n", b"My ID is: 0001\r\n")],
                           line_timeout=0.2) as d:
        assert d.get_id() == 1


# -- link ----------------------------------------------------------------------------
def test_open_bad_port_is_input_error_naming_it(tmp_path):
    missing = str(tmp_path / "no-such-tty")
    with pytest.raises(PortError, match="no-such-tty") as exc:
        open_serial(missing)
    assert isinstance(exc.value, InputError)
    with pytest.raises(PortError, match="cannot open port"):
        open_serial("nosuchscheme://x")


def test_link_lines_split_on_cr_or_lf_over_loop_url():
    link = Link("loop://")
    link.write(b"ok\r\n\r\nab\rcd\nrest")
    assert [link.readline(1.0) for _ in range(3)] == [b"ok", b"ab", b"cd"]
    with pytest.raises(LinkTimeout):
        link.readline(0.05)
    link.write(b"\n")
    assert link.readline(1.0) == b"rest"
    link.close()


def test_link_reconnect_backs_off_until_the_port_returns():
    calls = []

    def opener(spec):
        calls.append(spec)
        if 1 < len(calls) < 4:
            raise PortError("gone")
        return FakePort([])
    link = Link("x", opener=opener)
    link.reconnect(total_s=5.0, first_delay_s=0.001)
    assert len(calls) == 4 and link.reconnects == 1


def test_link_lost_on_read_failure_and_reconnect_gives_up():
    class Dead(FakePort):
        def read(self, n=1):
            raise serial.SerialException("device reports readiness to read but returned no data")

    def opener(spec):
        if opener.n:
            raise PortError("gone")
        opener.n += 1
        return Dead([])
    opener.n = 0
    link = Link("x", opener=opener)
    with pytest.raises(LinkLost):
        link.readline(1.0)
    with pytest.raises(LinkLost, match="did not come back"):
        link.reconnect(total_s=0.05, first_delay_s=0.01)


def test_grbl_home_position_checked_against_pull_off_and_options():
    """Stock 1.1h homes to minus $27 (whole steps); a build with 'Z' in [OPT:] to 0; a
    controller elsewhere is one the host cannot place poses on: one clear error."""
    dump = b"$27=1.000\r\n$100=80.000\r\n$101=1.111\r\n$102=1.111\r\nok\r\n"
    stock = [(b"$$\n", dump), (b"$H\n", b"ok\r\n"),
             (b"?", b"<Idle|MPos:-1.000,-0.900,-0.900|FS:0,0|Enc:-1.000>\r\n"),
             (b"?", b"<Idle|MPos:-1.000,-0.900,-0.900|FS:0,0|Enc:-1.000>\r\n")]
    with expected_protocol(GrblClient, stock) as g:
        g.settings()
        assert g.home(timeout=1.0).mpos == (-1.0, -0.9, -0.9)
    origin = [(b"$I\n", b"[VER:1.1h.20190830:]\r\n[OPT:VZ,15,128]\r\nok\r\n"), (b"$$\n", dump),
              (b"$H\n", b"ok\r\n"), (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
              (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n")]
    with expected_protocol(GrblClient, origin) as g:
        g.build_info()
        g.settings()
        assert g.origin_at_home and g.home(timeout=1.0).mpos == (0.0, 0.0, 0.0)
    wrong = [(b"$$\n", dump), (b"$H\n", b"ok\r\n"),
             (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
             (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n")]
    with expected_protocol(GrblClient, wrong) as g:
        g.settings()
        with pytest.raises(InputError, match=r"after \$H the machine is at 0.000,0.000,0.000, "
                                              r"expected -1.000,-0.900,-0.900"):
            g.home(timeout=1.0)


def test_a_feed_hold_the_line_made_is_resumed():
    """A space of a move line flipped into '!' holds the motion: the host never sends it, so
    a completed hold is resumed with '~' instead of waiting out the move's timeout."""
    pairs = [(b"?", b"<Hold:0|MPos:-60.000,-334.800,-540.000|FS:0,0|Enc:-60.000>\r\n"),
             (b"~", b""),
             (b"?", b"<Run|MPos:-90.000,-334.800,-540.000|FS:600,0|Enc:-90.000>\r\n"),
             (b"?", b"<Idle|MPos:-160.000,-334.800,-540.000|FS:0,0|Enc:-160.000>\r\n"),
             (b"?", b"<Idle|MPos:-160.000,-334.800,-540.000|FS:0,0|Enc:-160.000>\r\n")]
    with expected_protocol(GrblClient, pairs, poll_s=0.0) as g:
        st = g.wait_idle((-160.0, -334.8, -540.0), timeout=2.0)
    assert st.idle and g.holds_resumed == 1


def test_a_move_garbled_into_another_target_is_sent_again_without_a_reset():
    from rig.config import RigConfig
    from rig.kinematics import MachinePos
    from rig.serial_devices import SerialGantry
    from rig.testing import FakePort
    from rig.link import Link
    move = b"G53 G0 X-160.000 Y-185.400 Z-540.000\n"
    idle = b"<Idle|MPos:%s|FS:0,0|Enc:%s>\r\n"
    pairs = [(move, b"ok\r\n"),                                   # arrived as
             (b"?", idle % (b"-100.000,-185.400,-540.000", b"-100.000")),
             (b"?", idle % (b"-100.000,-185.400,-540.000", b"-100.000")),
             (move, b"ok\r\n"),
             (b"?", idle % (b"-160.000,-185.400,-540.000", b"-160.000")),
             (b"?", idle % (b"-160.000,-185.400,-540.000", b"-160.000"))]
    port = FakePort(pairs)
    g = SerialGantry(Link("fake", opener=lambda spec: port, name="gantry"), RigConfig())
    g.client.poll_s = 0.0
    g._at = (-1.0, -0.9, -0.9)
    st = g.move(MachinePos(-160.0, -185.4, -540.0), timeout=2.0)
    assert st.mpos[:3] == (-160.0, -185.4, -540.0) and g.moves_sent_again == 1
    assert not port.pairs


def test_a_build_info_that_lost_a_digit_of_the_rx_buffer_is_not_believed():
    # '[OPT:V,15,128]' with the '1' dropped on the wire: a 28-byte buffer holds no whole line,
    # so the default is kept and an ordinary move line still goes out
    reply = b"[VER:1.1h.20190830:]\r\n[OPT:V,15,28]\r\nok\r\n"
    with expected_protocol(GrblClient, [(b"$I\n", reply),
                                        (b"G53 G0 X-160.000 Y-195.300 Z-540.000\n", b"ok\r\n")]) as g:
        g.build_info()
        assert g.rx_buffer_size == 128
        g.move_to(-160.0, -195.3, -540.0)

